//! `up`'s own training defaults and how they are layered under what the user gives.

use anyhow::Context;

use crate::config::ConfigArgs;

/// `up`'s own training defaults, for sample efficiency in its minutes: half the envs, so twice
/// the gradient steps per env step at about the same cost per step; a KL target twice rsl_rl's,
/// so that each update moves the policy further; and half the entropy bonus, so that the action
/// noise falls as the gait forms (BENCHMARKS.md, "`up`, walking in fewer env steps"). Measured
/// with the MLP on `flat`: it walks after ~2.8-3.1 M env steps, where the plain defaults need
/// ~7.4 M. They apply to every task and model `up` runs, though only the MLP on `flat` was
/// measured. Each applies unless the run's `--config` file or a `--set` gives its key (a
/// `--set` would win anyway; leaving the default out keeps the command lines and `config.toml`
/// free of a key given twice). `dynamite train` and the study's presets do not use them (the
/// study trains every arm by one protocol).
pub const UP_DEFAULTS: &[(&str, &str)] = &[
    ("ppo.n_envs", "256"),
    ("ppo.desired_kl", "0.02"),
    ("ppo.entropy_coef", "0.005"),
];

/// `config` with each of [`UP_DEFAULTS`] the user did not set put first among its overrides,
/// so that presets lose to it and everything the user gives wins over it.
pub(super) fn with_up_defaults(config: &ConfigArgs) -> anyhow::Result<ConfigArgs> {
    let file: Option<toml::Table> = match &config.config {
        Some(path) => Some(
            std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?
                .parse()
                .with_context(|| format!("parsing {}", path.display()))?,
        ),
        None => None,
    };
    let set_by_user = |key: &str| {
        let in_overrides = config
            .overrides
            .iter()
            .any(|o| o.split_once('=').is_some_and(|(k, _)| k.trim() == key));
        let in_file = file.as_ref().is_some_and(|t| toml_has_key(t, key));
        in_overrides || in_file
    };
    let mut out = config.clone();
    out.overrides = UP_DEFAULTS
        .iter()
        .filter(|(key, _)| !set_by_user(key))
        .map(|(key, value)| format!("{key}={value}"))
        .chain(config.overrides.iter().cloned())
        .collect();
    Ok(out)
}

/// Whether the dotted `key` (`ppo.n_envs`) names a value in `table`.
fn toml_has_key(table: &toml::Table, key: &str) -> bool {
    let mut node = table;
    let mut parts = key.split('.').peekable();
    while let Some(part) = parts.next() {
        match (node.get(part), parts.peek()) {
            (Some(_), None) => return true,
            (Some(toml::Value::Table(t)), Some(_)) => node = t,
            _ => return false,
        }
    }
    false
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(config: Option<std::path::PathBuf>, overrides: &[&str]) -> ConfigArgs {
        ConfigArgs {
            task: None,
            gains: None,
            rewards: None,
            model: None,
            config,
            overrides: overrides.iter().map(|s| s.to_string()).collect(),
        }
    }

    #[test]
    fn ups_defaults_apply_unless_the_user_sets_the_key() {
        let plain = with_up_defaults(&args(None, &[]))
            .expect("defaults")
            .resolve_run()
            .expect("config");
        assert_eq!(plain.ppo.n_envs, 256);
        assert_eq!(plain.ppo.desired_kl, 0.02);
        assert_eq!(plain.ppo.entropy_coef, 0.005);

        let set = with_up_defaults(&args(None, &["ppo.n_envs=512"])).expect("defaults");
        let cfg = set.resolve_run().expect("config");
        assert_eq!(
            (cfg.ppo.n_envs, cfg.ppo.desired_kl),
            (512, 0.02),
            "--set wins, the rest applies"
        );

        let dir = std::env::temp_dir().join(format!("dynamite-up-defaults-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let file = dir.join("run.toml");
        std::fs::write(&file, "[ppo]\ndesired_kl = 0.01\n").expect("config file");
        let cfg = with_up_defaults(&args(Some(file), &[]))
            .expect("defaults")
            .resolve_run()
            .expect("config");
        assert_eq!(
            (cfg.ppo.n_envs, cfg.ppo.desired_kl),
            (256, 0.01),
            "the --config file wins"
        );
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn dotted_keys_are_found_only_where_they_name_a_value() {
        let t: toml::Table = "[ppo]\nn_envs = 64\n[ppo.late_entropy]\ncoef = 0.1\n"
            .parse()
            .expect("toml");
        assert!(toml_has_key(&t, "ppo.n_envs"));
        assert!(toml_has_key(&t, "ppo.late_entropy.coef"));
        assert!(!toml_has_key(&t, "ppo.desired_kl"));
        assert!(!toml_has_key(&t, "ppo.n_envs.x"));
        assert!(!toml_has_key(&t, "train"));
        let dotted: toml::Table = "ppo.desired_kl = 0.01\n".parse().expect("toml");
        assert!(
            toml_has_key(&dotted, "ppo.desired_kl"),
            "a top-level dotted key is a nested table"
        );
    }
}
