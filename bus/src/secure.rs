//! A run's own bus security, built from zenoh's own parts: a certificate authority made for the
//! run, one certificate per role (the role is the certificate's common name), mutual TLS on every
//! link, and the router's access-control rules with `default_permission: "deny"`.
//!
//! Who may do what is the table in [`grants`]: the learner publishes the run's specification,
//! weights, control, checkpoints and its metrics; actors publish trajectory chunks and
//! heartbeats; the evaluator publishes its metrics; `watch` only reads. Zenoh's rules are fixed
//! when the router starts and cannot put a certificate's name into a key expression, so all
//! actors share one certificate and one rule (`traj/*`, `heartbeat/*`): the learner, not the
//! router, keeps one actor's data apart from another's (its admission table).
//!
//! A credentials directory holds `ca.pem` and `<role>.pem` / `<role>.key` for every role. Keys are
//! written with mode 0600. The authority's own key is not kept: a new run gets a new authority,
//! so credentials of one run never open another.

use std::path::{Path, PathBuf};

use serde_json::{Value, json};

/// What a process is on the bus; its certificate's common name is `dynamite-<name>`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Role {
    /// The zenoh router every service connects to.
    Router,
    /// The learner service.
    Learner,
    /// An actor service (all actors share this role).
    Actor,
    /// The evaluator service.
    Evaluator,
    /// A reader: `dynamite watch` and `up`'s live view.
    Watch,
}

impl Role {
    /// Every role, the router first.
    pub const ALL: [Role; 5] = [Role::Router, Role::Learner, Role::Actor, Role::Evaluator, Role::Watch];

    /// The role's name (file names, messages).
    pub fn name(self) -> &'static str {
        match self {
            Role::Router => "router",
            Role::Learner => "learner",
            Role::Actor => "actor",
            Role::Evaluator => "evaluator",
            Role::Watch => "watch",
        }
    }

    /// The common name of the role's certificate, which the router's rules name.
    pub fn common_name(self) -> String {
        format!("dynamite-{}", self.name())
    }
}

/// What a role may do, as key expressions under `dynamite/<run>/`.
#[derive(Debug, Clone, Copy)]
pub struct Grant {
    /// The role.
    pub role: Role,
    /// Keys it publishes on.
    pub publishes: &'static [&'static str],
    /// Keys it answers queries on.
    pub serves: &'static [&'static str],
    /// Keys it subscribes to.
    pub subscribes: &'static [&'static str],
    /// Keys it queries.
    pub queries: &'static [&'static str],
}

/// Who may do what (the roles of the system design; `proto::keys` lists the keys).
pub fn grants() -> [Grant; 4] {
    [
        Grant {
            role: Role::Learner,
            publishes: &["weights", "control", "ckpt", "metrics/learner"],
            serves: &["spec", "weights/latest", "ckpt/*", "join/*"],
            subscribes: &["traj/*", "heartbeat/*", "metrics/evaluator"],
            queries: &[],
        },
        Grant {
            role: Role::Actor,
            publishes: &["traj/*", "heartbeat/*"],
            serves: &[],
            subscribes: &["weights", "control"],
            queries: &["spec", "weights/latest", "join/*"],
        },
        Grant {
            role: Role::Evaluator,
            publishes: &["metrics/evaluator"],
            serves: &[],
            subscribes: &["ckpt", "control", "metrics/learner"],
            queries: &["spec", "ckpt/*"],
        },
        Grant {
            role: Role::Watch,
            publishes: &[],
            serves: &[],
            subscribes: &["**"],
            queries: &["**"],
        },
    ]
}

/// One access-control rule: these messages, in this direction, on these keys, are allowed.
fn rule(id: String, messages: &[&str], flow: &str, keys: &[&str]) -> Value {
    let key_exprs: Vec<String> = keys.iter().map(|k| format!("dynamite/*/{k}")).collect();
    json!({
        "id": id,
        "messages": messages,
        "flows": [flow],
        "permission": "allow",
        "key_exprs": key_exprs,
    })
}

/// The rules of one grant. Directions are the router's: `ingress` is what the role sends,
/// `egress` what the router passes on to it. A publisher must also hear of subscribers (zenoh
/// filters on the writer's side) and a querier of queryables.
fn grant_rules(g: &Grant) -> Vec<Value> {
    let name = g.role.name();
    let mut rules = Vec::new();
    let mut add = |what: &str, messages: &[&str], flow: &str, keys: &[&str]| {
        if !keys.is_empty() {
            rules.push(rule(format!("{name}-{what}-{flow}"), messages, flow, keys));
        }
    };
    add("publish", &["put", "delete"], "ingress", g.publishes);
    add("publish", &["declare_subscriber"], "egress", g.publishes);
    add("serve", &["declare_queryable", "reply"], "ingress", g.serves);
    add("serve", &["query"], "egress", g.serves);
    add("subscribe", &["declare_subscriber"], "ingress", g.subscribes);
    add("subscribe", &["put", "delete"], "egress", g.subscribes);
    add("query", &["query"], "ingress", g.queries);
    add("query", &["reply", "declare_queryable"], "egress", g.queries);
    rules
}

/// The router's `access_control` section: default deny, one subject per role (its
/// certificate's common name) and the rules of its grant.
pub fn access_control() -> Value {
    let grants = grants();
    let rules: Vec<Value> = grants.iter().flat_map(grant_rules).collect();
    let subjects: Vec<Value> = grants
        .iter()
        .map(|g| json!({ "id": g.role.name(), "cert_common_names": [g.role.common_name()] }))
        .collect();
    let policies: Vec<Value> = grants
        .iter()
        .map(|g| {
            let ids: Vec<Value> = grant_rules(g).iter().map(|r| r["id"].clone()).collect();
            json!({ "id": g.role.name(), "rules": ids, "subjects": [g.role.name()] })
        })
        .collect();
    json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    })
}

/// A failure to make or find credentials.
#[derive(Debug, thiserror::Error)]
pub enum CredentialsError {
    /// A file could not be written or read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// A certificate could not be made.
    #[error("making the {role} certificate: {why}")]
    Certificate {
        /// The role.
        role: &'static str,
        /// rcgen's message.
        why: String,
    },
    /// A host name is not a DNS name or an IP address.
    #[error("host {0:?}: not a DNS name or an IP address")]
    Host(String),
}

/// A credentials directory.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Credentials {
    dir: PathBuf,
}

/// How long made certificates are valid.
const VALID_DAYS: i64 = 365;

impl Credentials {
    /// The credentials in `dir` for `role`, checking that the authority's certificate and the
    /// role's certificate and key are there (a machine needs only its own role's files).
    pub fn open(dir: &Path, role: Role) -> Result<Self, CredentialsError> {
        let c = Self { dir: dir.to_path_buf() };
        for f in [c.ca(), c.cert(role), c.key(role)] {
            if !f.is_file() {
                return Err(CredentialsError::Io {
                    path: f,
                    source: std::io::Error::new(
                        std::io::ErrorKind::NotFound,
                        "missing: make it with `dynamite credentials`",
                    ),
                });
            }
        }
        Ok(c)
    }

    /// Makes a new authority and a certificate for every role in `dir`. The router's
    /// certificate names `localhost`, `127.0.0.1`, `::1` and `hosts` (the names clients reach it
    /// by: TLS checks them).
    pub fn generate(dir: &Path, hosts: &[String]) -> Result<Self, CredentialsError> {
        use rcgen::{
            BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
            KeyUsagePurpose,
        };
        if let Some(bad) = hosts.iter().find(|h| !valid_host(h)) {
            return Err(CredentialsError::Host(bad.clone()));
        }
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| CredentialsError::Io { path, source }
        };
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let c = Self { dir: dir.to_path_buf() };
        let cert_err = |role: Role| {
            move |e: rcgen::Error| CredentialsError::Certificate {
                role: role.name(),
                why: e.to_string(),
            }
        };
        let now = time::OffsetDateTime::now_utc();
        let validity = |p: &mut CertificateParams| {
            p.not_before = now - time::Duration::days(1);
            p.not_after = now + time::Duration::days(VALID_DAYS);
        };

        let ca_key = KeyPair::generate().map_err(cert_err(Role::Router))?;
        let mut ca = CertificateParams::default();
        ca.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
        ca.distinguished_name.push(DnType::CommonName, "dynamite run authority");
        ca.key_usages = vec![
            KeyUsagePurpose::KeyCertSign,
            KeyUsagePurpose::CrlSign,
            KeyUsagePurpose::DigitalSignature,
        ];
        validity(&mut ca);
        let ca_cert = ca.self_signed(&ca_key).map_err(cert_err(Role::Router))?;
        write(&c.ca(), ca_cert.pem().as_bytes(), false)?;
        let issuer = Issuer::new(ca, ca_key);

        for role in Role::ALL {
            let names: Vec<String> = if role == Role::Router {
                let mut n = vec!["localhost".to_string(), "127.0.0.1".into(), "::1".into()];
                n.extend(hosts.iter().cloned());
                n
            } else {
                Vec::new()
            };
            let mut p = CertificateParams::new(names).map_err(cert_err(role))?;
            p.distinguished_name.push(DnType::CommonName, role.common_name());
            p.use_authority_key_identifier_extension = true;
            p.key_usages = vec![KeyUsagePurpose::DigitalSignature];
            // The router is also a client when it connects to other routers.
            p.extended_key_usages = if role == Role::Router {
                vec![ExtendedKeyUsagePurpose::ServerAuth, ExtendedKeyUsagePurpose::ClientAuth]
            } else {
                vec![ExtendedKeyUsagePurpose::ClientAuth]
            };
            validity(&mut p);
            let key = KeyPair::generate().map_err(cert_err(role))?;
            let cert = p.signed_by(&key, &issuer).map_err(cert_err(role))?;
            write(&c.cert(role), cert.pem().as_bytes(), false)?;
            write(&c.key(role), key.serialize_pem().as_bytes(), true)?;
        }
        Ok(c)
    }

    /// The directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The authority's certificate.
    pub fn ca(&self) -> PathBuf {
        self.dir.join("ca.pem")
    }

    /// A role's certificate.
    pub fn cert(&self, role: Role) -> PathBuf {
        self.dir.join(format!("{}.pem", role.name()))
    }

    /// A role's private key.
    pub fn key(&self, role: Role) -> PathBuf {
        self.dir.join(format!("{}.key", role.name()))
    }
}

/// Whether `h` is an IP address or a DNS name (labels of letters, digits and '-', 1-63 long).
fn valid_host(h: &str) -> bool {
    h.parse::<std::net::IpAddr>().is_ok()
        || (h.len() <= 253
            && h.split('.').all(|l| {
                !l.is_empty()
                    && l.len() <= 63
                    && !l.starts_with('-')
                    && l.chars().all(|c| c.is_ascii_alphanumeric() || c == '-')
            }))
}

/// Writes `bytes` to `path` (atomically; owner-only when `private`).
fn write(path: &Path, bytes: &[u8], private: bool) -> Result<(), CredentialsError> {
    use std::io::Write;
    let err = |source| CredentialsError::Io {
        path: path.to_path_buf(),
        source,
    };
    let tmp = path.with_extension("tmp");
    let mut options = std::fs::OpenOptions::new();
    options.write(true).create(true).truncate(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        options.mode(if private { 0o600 } else { 0o644 });
    }
    let mut f = options.open(&tmp).map_err(err)?;
    f.write_all(bytes).map_err(err)?;
    f.sync_all().map_err(err)?;
    std::fs::rename(&tmp, path).map_err(err)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_role_but_the_router_has_a_policy_and_no_rule_allows_everything() {
        let acl = access_control();
        assert_eq!(acl["default_permission"], "deny");
        let policies = acl["policies"].as_array().expect("policies");
        assert_eq!(policies.len(), 4);
        for r in acl["rules"].as_array().expect("rules") {
            for k in r["key_exprs"].as_array().expect("keys") {
                let k = k.as_str().expect("str");
                assert!(k.starts_with("dynamite/*/"), "{k}");
            }
            assert_eq!(r["permission"], "allow");
        }
    }

    #[test]
    fn only_the_learner_may_publish_or_serve_what_actors_and_the_evaluator_trust() {
        let trusted = [
            "spec",
            "weights",
            "weights/latest",
            "control",
            "ckpt",
            "ckpt/*",
            "metrics/learner",
            "join/*",
        ];
        for g in grants() {
            for key in trusted {
                let may = g.publishes.contains(&key) || g.serves.contains(&key);
                assert_eq!(may, g.role == Role::Learner, "{:?} on {key}", g.role);
            }
        }
    }

    #[test]
    fn made_credentials_open_and_keys_are_private() {
        let dir = std::env::temp_dir().join(format!("dynamite-creds-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let c = Credentials::generate(&dir, &["learner-host.example".into(), "10.0.0.5".into()]).expect("generate");
        let again = Credentials::open(&dir, Role::Actor).expect("open");
        assert_eq!(c, again);
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = std::fs::metadata(c.key(Role::Actor)).expect("key").permissions().mode();
            assert_eq!(mode & 0o077, 0, "{mode:o}");
        }
        std::fs::remove_file(c.key(Role::Evaluator)).expect("rm");
        let e = Credentials::open(&dir, Role::Evaluator).expect_err("a missing key is named");
        assert!(e.to_string().contains("evaluator.key"), "{e}");
        assert!(
            Credentials::open(&dir, Role::Actor).is_ok(),
            "an actor needs only its own files"
        );
        for bad in ["not a host!", "", "a..b", "-x.example"] {
            assert!(Credentials::generate(&dir, &[bad.into()]).is_err(), "{bad:?}");
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
}
