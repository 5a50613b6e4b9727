//! The router's access control and mutual TLS, key by key: a secure router, a session per role
//! with that role's certificate, and sessions with no certificate at all. Each refusal is
//! checked against an allowed message on the same key that does arrive, so a test cannot pass
//! because nothing arrives at all. Readers and forgers are always different sessions: zenoh
//! delivers a session's own messages to itself without the router.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use bus::secure::{Credentials, Role};
use bus::{Bus, BusConfig, Mode, Secure};

struct Fixture {
    creds: Credentials,
    endpoint: String,
    _router: Bus,
    dir: PathBuf,
}

impl Drop for Fixture {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

fn fixture(name: &str) -> Fixture {
    let dir = std::env::temp_dir().join(format!("dynamite-acl-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let creds = Credentials::generate(&dir, &[]).expect("credentials");
    let port = bus::free_local_port().expect("port");
    let endpoint = format!("tls/127.0.0.1:{port}");
    let router = Bus::open(&BusConfig {
        mode: Mode::Router,
        connect: vec![],
        listen: vec![endpoint.clone()],
        secure: Some(Secure {
            credentials: creds.clone(),
            role: Role::Router,
        }),
        ..BusConfig::default()
    })
    .expect("secure router");
    Fixture {
        creds,
        endpoint,
        _router: router,
        dir,
    }
}

impl Fixture {
    fn session(&self, role: Role) -> Bus {
        Bus::open(&BusConfig {
            connect: vec![self.endpoint.clone()],
            secure: Some(Secure {
                credentials: self.creds.clone(),
                role,
            }),
            ..BusConfig::default()
        })
        .unwrap_or_else(|e| panic!("{role:?} joins: {e}"))
    }
}

/// Publishes on `key` from `from` until `sub` gets a message (true) or `patience` passes.
fn arrives(from: &Bus, sub: &bus::Subscription, key: &str, bytes: &[u8], patience: Duration) -> bool {
    let start = Instant::now();
    while start.elapsed() < patience {
        from.put(key, bytes.to_vec()).expect("put");
        // Earlier messages on the key may still be queued: only these bytes count.
        while let Some(m) = sub.recv_timeout(Duration::from_millis(100)) {
            if m.key == key && m.bytes == bytes {
                return true;
            }
        }
    }
    false
}

#[test]
fn only_the_learner_publishes_weights_control_and_checkpoint_announcements() {
    let f = fixture("publish");
    let learner = f.session(Role::Learner);
    let actor = f.session(Role::Actor);
    let reading_evaluator = f.session(Role::Evaluator);
    let intruder = f.session(Role::Actor);
    let evaluator = f.session(Role::Evaluator);
    let watch = f.session(Role::Watch);
    for (key, reader) in [
        ("dynamite/r/weights", &actor),
        ("dynamite/r/control", &actor),
        ("dynamite/r/ckpt", &reading_evaluator),
    ] {
        let sub = reader.subscribe(key, 64).expect("subscribe");
        assert!(
            arrives(&learner, &sub, key, b"learner", Duration::from_secs(10)),
            "the learner's {key} arrives"
        );
        for (who, from) in [
            ("an actor", &intruder),
            ("the evaluator", &evaluator),
            ("watch", &watch),
        ] {
            assert!(
                !arrives(from, &sub, key, b"forged", Duration::from_millis(600)),
                "{who} published on {key}"
            );
        }
    }
}

#[test]
fn actors_publish_only_their_data_and_the_evaluator_only_its_metrics() {
    let f = fixture("data");
    let learner = f.session(Role::Learner);
    let actor = f.session(Role::Actor);
    let evaluator = f.session(Role::Evaluator);
    let watch = f.session(Role::Watch);
    let traj = learner.subscribe("dynamite/r/traj/*", 64).expect("sub");
    assert!(arrives(
        &actor,
        &traj,
        "dynamite/r/traj/a0",
        b"chunk",
        Duration::from_secs(10)
    ));
    assert!(!arrives(
        &evaluator,
        &traj,
        "dynamite/r/traj/a0",
        b"forged",
        Duration::from_millis(600)
    ));
    let metrics = watch.subscribe("dynamite/r/metrics/*", 64).expect("sub");
    assert!(arrives(
        &evaluator,
        &metrics,
        "dynamite/r/metrics/evaluator",
        b"eval",
        Duration::from_secs(10)
    ));
    assert!(!arrives(
        &actor,
        &metrics,
        "dynamite/r/metrics/evaluator",
        b"forged",
        Duration::from_millis(600)
    ));
    assert!(!arrives(
        &actor,
        &metrics,
        "dynamite/r/metrics/learner",
        b"forged",
        Duration::from_millis(600)
    ));
    assert!(arrives(
        &learner,
        &metrics,
        "dynamite/r/metrics/learner",
        b"learner",
        Duration::from_secs(10)
    ));
}

#[test]
fn only_the_learner_answers_queries_and_actors_cannot_fetch_checkpoints() {
    let f = fixture("query");
    let learner = f.session(Role::Learner);
    let actor = f.session(Role::Actor);
    let intruder = f.session(Role::Actor);
    let evaluator = f.session(Role::Evaluator);
    let _spec = learner
        .serve("dynamite/r/spec", |_| Some(b"spec".to_vec()))
        .expect("serve");
    let _ckpt = learner
        .serve("dynamite/r/ckpt/*", |_| Some(b"ckpt".to_vec()))
        .expect("serve");
    // A forged answer to the evaluator's checkpoint query, from an actor's session.
    let _forged = intruder
        .serve("dynamite/r/ckpt/*", |_| Some(b"forged".to_vec()))
        .expect("declare");
    let get = |bus: &Bus, key: &str| {
        let start = Instant::now();
        loop {
            let got = bus.get(key, Duration::from_millis(500)).expect("get");
            if got.is_some() || start.elapsed() > Duration::from_secs(5) {
                return got;
            }
        }
    };
    assert_eq!(get(&actor, "dynamite/r/spec"), Some(b"spec".to_vec()));
    for _ in 0..5 {
        assert_eq!(
            get(&evaluator, "dynamite/r/ckpt/3"),
            Some(b"ckpt".to_vec()),
            "only the learner's answer"
        );
    }
    assert_eq!(
        actor.get("dynamite/r/ckpt/3", Duration::from_secs(1)).expect("get"),
        None
    );
}

#[test]
fn a_session_without_a_certificate_of_the_run_cannot_join() {
    let f = fixture("outsider");
    let plain_tcp = f.endpoint.replacen("tls/", "tcp/", 1);
    let quick = Duration::from_secs(2);
    let outsider = Bus::open(&BusConfig {
        connect: vec![plain_tcp],
        connect_timeout: quick,
        ..BusConfig::default()
    });
    assert!(outsider.is_err(), "plain TCP to the TLS port");
    // Certificates of another run: the router's authority did not sign them.
    let other_dir = f.dir.join("other-run");
    let other = Credentials::generate(&other_dir, &[]).expect("credentials");
    let foreign = Bus::open(&BusConfig {
        connect: vec![f.endpoint.clone()],
        connect_timeout: quick,
        secure: Some(Secure {
            credentials: other,
            role: Role::Learner,
        }),
        ..BusConfig::default()
    });
    assert!(foreign.is_err(), "a learner certificate of another run");
    assert!(
        Bus::open(&BusConfig {
            connect: vec![f.endpoint.clone()],
            secure: Some(Secure {
                credentials: f.creds.clone(),
                role: Role::Watch
            }),
            ..BusConfig::default()
        })
        .is_ok()
    );
}

#[test]
fn a_secure_session_refuses_plain_endpoints() {
    let dir = std::env::temp_dir().join(format!("dynamite-acl-plain-{}", std::process::id()));
    let creds = Credentials::generate(&dir, &[]).expect("credentials");
    let e = Bus::open(&BusConfig {
        connect: vec!["tcp/127.0.0.1:1".into()],
        secure: Some(Secure {
            credentials: creds,
            role: Role::Actor,
        }),
        ..BusConfig::default()
    })
    .err()
    .expect("refused");
    assert!(e.to_string().contains("tls/"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}
