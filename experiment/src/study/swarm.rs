//! The study's cells side by side on a Docker Swarm (`dynamite study --swarm`): each cell is its
//! own run on its own stack (`deploy/stack.yml`: a router, the learner and the cell's actors on a
//! private overlay network, with the cell's own credentials as secrets), at most `parallel` at
//! once. The learner writes into the study directory on the manager, so a finished cell is
//! evaluated and reported here as an in-process one is; a cell partly trained on the swarm is
//! resumed by its learner (`--resume-if-any`), and a trained one is skipped.
//!
//! The study is learner-bound: more actors do not shorten a cell's PPO update, but cells run on
//! separate learners do run side by side.

use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};

use super::{Cell, Preset};

/// The stack every cell is deployed with (the one users deploy by hand).
pub const STACK_TEMPLATE: &str = include_str!("../../../deploy/stack.yml");

/// Where the stack mounts the study directory in the learner's container.
const CONTAINER_RUNS: &str = "/work/runs";

/// How often a running cell is looked at.
const POLL: Duration = Duration::from_secs(5);

/// The first router port published by the study's stacks (host mode: one port per cell at once).
const FIRST_ROUTER_PORT: u16 = 17447;

/// How the study uses the swarm.
#[derive(Debug, Clone, PartialEq)]
pub struct SwarmOptions {
    /// Cells trained at once.
    pub parallel: usize,
    /// Actor replicas per cell (the cell's envs are split between them).
    pub actors: usize,
    /// The image every service runs (on every node).
    pub image: String,
}

/// A cell deployed as a stack.
#[derive(Debug)]
struct Deployed {
    cell: Cell,
    stack: String,
    port_slot: usize,
    since: Instant,
}

/// What a look at a deployed cell finds.
#[derive(Debug, PartialEq)]
enum CellState {
    Training,
    Trained(PathBuf),
    Failed(String),
}

/// The stack name of a cell (`dyn-<preset>-<task>-<model>-s<seed>`: Docker's allowed characters).
pub fn stack_name(preset: &str, cell: &Cell) -> String {
    format!("dyn-{preset}-{}-{}-s{}", cell.task, cell.model, cell.seed)
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '-'
            }
        })
        .collect()
}

/// The environment `docker stack deploy` gets for `cell`: the stack's settings, which resolve
/// to the configuration the study trains every cell with (`super::training_layers`) plus how
/// the batch is split between the actors.
pub fn stack_env(p: &Preset, cell: &Cell, opts: &SwarmOptions, study_dir: &Path, port: u16) -> Vec<(String, String)> {
    let actor_envs = p.n_envs.div_ceil(opts.actors.max(1));
    [
        ("IMAGE", opts.image.clone()),
        ("RUN", cell.id()),
        ("RUNS_DIR", study_dir.display().to_string()),
        ("BUS", study_dir.join(cell.id()).join("bus").display().to_string()),
        ("TASK", cell.task.to_string()),
        ("MODEL", cell.model.to_string()),
        ("SEED", cell.seed.to_string()),
        ("N_ENVS", p.n_envs.to_string()),
        ("ACTOR_ENVS", actor_envs.to_string()),
        ("ITERATIONS", p.iterations.to_string()),
        ("MINUTES", "0".to_string()),
        ("CHECKPOINT_EVERY", super::CHECKPOINT_EVERY.to_string()),
        ("SIM_THREADS", "1".to_string()),
        ("ACTORS", opts.actors.to_string()),
        // The study evaluates each cell itself once it is trained.
        ("EVALUATORS", "0".to_string()),
        ("ROUTER_PORT", port.to_string()),
        // The study's protocol layer, where the learner sees the study directory.
        (
            "CONFIG",
            if p.protocol.is_empty() {
                "/dev/null".into()
            } else {
                format!("{CONTAINER_RUNS}/protocol.toml")
            },
        ),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect()
}

/// The learner's command in `deploy/stack.yml`, one flag per line, uninterpolated.
fn template_learner_flags() -> anyhow::Result<Vec<&'static str>> {
    let service = STACK_TEMPLATE
        .split("\n  learner:\n")
        .nth(1)
        .and_then(|rest| rest.split("\n  actor:\n").next())
        .context("deploy/stack.yml has no learner service before its actor service")?;
    if !service.contains(&format!("target: {CONTAINER_RUNS}\n")) {
        bail!("deploy/stack.yml's learner does not mount the study directory at {CONTAINER_RUNS}");
    }
    Ok(service.lines().filter_map(|l| l.trim().strip_prefix("- --")).collect())
}

/// `${NAME:-default}` and `${NAME:?message}` with `env`, as `docker stack deploy` does.
fn interpolate(text: &str, env: &BTreeMap<String, String>) -> anyhow::Result<String> {
    let mut out = String::new();
    let mut rest = text;
    while let Some(start) = rest.find("${") {
        out.push_str(&rest[..start]);
        let end = rest[start..].find('}').context("an unclosed ${ in deploy/stack.yml")? + start;
        let inner = &rest[start + 2..end];
        let value = match (inner.split_once(":-"), inner.split_once(":?")) {
            (Some((name, default)), _) => env.get(name).map(String::as_str).unwrap_or(default),
            (None, Some((name, _))) => env
                .get(name)
                .map(String::as_str)
                .with_context(|| format!("{name} is required by deploy/stack.yml"))?,
            (None, None) => env.get(inner).map(String::as_str).unwrap_or(""),
        };
        out.push_str(value);
        rest = &rest[end + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

/// The configuration layers the learner of a stack deployed with `env` resolves, read off
/// `deploy/stack.yml`'s learner command (a flag it lacks takes the learner's default), with a
/// `--config` under the container's study directory (`CONTAINER_RUNS`) found under `RUNS_DIR`.
pub fn stack_learner_layers(env: &[(String, String)]) -> anyhow::Result<spec::Layers> {
    let env: BTreeMap<String, String> = env.iter().cloned().collect();
    let flags = template_learner_flags()?
        .into_iter()
        .map(|f| interpolate(f, &env))
        .collect::<anyhow::Result<Vec<String>>>()?;
    let flag = |name: &str, default: &str| {
        flags
            .iter()
            .find_map(|f| f.strip_prefix(&format!("{name}=")))
            .unwrap_or(default)
            .to_string()
    };
    let config = match flag("config", "").as_str() {
        "" | "/dev/null" => None,
        path => Some(
            match (Path::new(path).strip_prefix(CONTAINER_RUNS), env.get("RUNS_DIR")) {
                (Ok(inside), Some(runs)) => Path::new(runs).join(inside),
                _ => PathBuf::from(path),
            },
        ),
    };
    Ok(spec::Layers {
        task: flag("task", "flat"),
        gains: flag("gains", "train"),
        rewards: flag("rewards", "isaaclab"),
        model: flag("model", "mlp"),
        config,
        overrides: flags
            .iter()
            .filter_map(|f| f.strip_prefix("set="))
            .map(str::to_string)
            .collect(),
    })
}

fn docker(args: &[&str]) -> anyhow::Result<String> {
    docker_with_env(args, &[])
}

fn docker_with_env(args: &[&str], env: &[(String, String)]) -> anyhow::Result<String> {
    let out = Command::new("docker")
        .args(args)
        .envs(env.iter().map(|(k, v)| (k, v)))
        .output()
        .with_context(|| format!("running `docker {}` (is Docker installed?)", args.join(" ")))?;
    if !out.status.success() {
        bail!(
            "`docker {}` failed: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

/// Checks that this machine manages a swarm and has the image, naming the fix when not.
fn check_swarm(image: &str) -> anyhow::Result<()> {
    let state = docker(&[
        "info",
        "--format",
        "{{.Swarm.LocalNodeState}} {{.Swarm.ControlAvailable}}",
    ])?;
    if state.trim() != "active true" {
        bail!(
            "this machine is not a Docker Swarm manager (swarm state: {}): run `docker swarm init`, or \
             train without --swarm",
            state.trim()
        );
    }
    docker(&["image", "inspect", "--format", "{{.Id}}", image]).with_context(|| {
        format!(
            "no image `{image}` here: build it with `cargo build --release && deploy/local-image.sh` (and load \
             it on every node)"
        )
    })?;
    Ok(())
}

/// Refuses a cell whose directory holds a checkpointed run started with another configuration
/// than its stack's (trained in process, or on a swarm with another `--actors`): its learner
/// would refuse to resume it, restart after restart. A run with no checkpoint yet starts afresh.
fn check_resumable(p: &Preset, cell: &Cell, env: &[(String, String)], study_dir: &Path) -> anyhow::Result<()> {
    let run_dir = study_dir.join(cell.id());
    if learner::latest_checkpoint(&run_dir.join("ckpt"))?.is_none() {
        return Ok(());
    }
    stack_learner_layers(env)?
        .resolve_run()?
        .check_resume(&run_dir)
        .with_context(|| {
            format!(
                "{} was started with another configuration than its stack's: train it as it was started (without \
                 --swarm, or with the --actors it was started with), or move {} away to train it afresh",
                cell.run_name(p.name),
                run_dir.display()
            )
        })
}

/// Deploys `cell` as a stack, with credentials of its own.
fn deploy(
    p: &Preset,
    cell: &Cell,
    opts: &SwarmOptions,
    study_dir: &Path,
    port_slot: usize,
) -> anyhow::Result<Deployed> {
    let run_dir = study_dir.join(cell.id());
    let bus_dir = run_dir.join("bus");
    if !bus_dir.join("ca.pem").exists() {
        bus::secure::Credentials::generate(&bus_dir, &["router".to_string()])
            .with_context(|| format!("credentials in {}", bus_dir.display()))?;
    }
    let stack = stack_name(p.name, cell);
    let port = FIRST_ROUTER_PORT + port_slot as u16;
    let env = stack_env(p, cell, opts, study_dir, port);
    let template = study_dir.join("stack.yml").display().to_string();
    docker_with_env(&["stack", "deploy", "--compose-file", &template, &stack], &env)?;
    println!(
        "{}: deployed as stack {stack} (actors: {}, router port: {port})",
        cell.run_name(p.name),
        opts.actors
    );
    Ok(Deployed {
        cell: cell.clone(),
        stack,
        port_slot,
        since: Instant::now(),
    })
}

/// The learner's tasks as `docker service ps` reports them: (desired state, current state, error).
fn learner_tasks(stack: &str) -> anyhow::Result<Vec<(String, String, String)>> {
    let out = docker(&[
        "service",
        "ps",
        "--no-trunc",
        "--format",
        "{{.DesiredState}}|{{.CurrentState}}|{{.Error}}",
        &format!("{stack}_learner"),
    ])?;
    Ok(out
        .lines()
        .filter_map(|l| {
            let mut parts = l.splitn(3, '|');
            Some((
                parts.next()?.to_string(),
                parts.next()?.to_string(),
                parts.next().unwrap_or("").to_string(),
            ))
        })
        .collect())
}

/// Whether the deployed cell is still training, has reached its budget, or has failed (its
/// learner is no longer meant to run, and the budget is not reached).
fn look_at(p: &Preset, d: &Deployed, study_dir: &Path) -> anyhow::Result<CellState> {
    let dir = study_dir.join(d.cell.id());
    if let Some((_, stem)) = super::finished(p, &dir)? {
        return Ok(CellState::Trained(stem));
    }
    let tasks = learner_tasks(&d.stack)?;
    // A freshly deployed service may not list its task yet.
    if tasks.is_empty() && d.since.elapsed() < Duration::from_secs(60) {
        return Ok(CellState::Training);
    }
    if tasks
        .iter()
        .any(|(desired, _, _)| desired == "Running" || desired == "Ready")
    {
        return Ok(CellState::Training);
    }
    let last = tasks
        .first()
        .map(|(_, current, error)| format!("{current} {error}"))
        .unwrap_or_else(|| "no task".into());
    Ok(CellState::Failed(format!(
        "its learner stopped before the budget ({}): {}; see `docker service logs {}_learner`",
        p.iterations,
        last.trim(),
        d.stack
    )))
}

fn remove(stack: &str) {
    if let Err(e) = docker(&["stack", "rm", stack]) {
        tracing::warn!("removing stack {stack}: {e}");
    }
}

/// Trains `cells` on the swarm, at most `opts.parallel` at once; `trained` is called with each
/// cell's final checkpoint as soon as it is reached (evaluation and the report). Cells whose
/// learner fails are removed and named at the end; the others go on.
pub fn train_cells(
    p: &Preset,
    cells: Vec<Cell>,
    opts: &SwarmOptions,
    mut trained: impl FnMut(&Cell, &Path) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    check_swarm(&opts.image)?;
    let study_dir = std::path::absolute(super::study_dir(p))?;
    std::fs::create_dir_all(&study_dir).with_context(|| format!("creating {}", study_dir.display()))?;
    // The file every cell's stack is deployed from (`deploy` reads it there).
    let template = study_dir.join("stack.yml");
    std::fs::write(&template, STACK_TEMPLATE).with_context(|| format!("writing {}", template.display()))?;
    // Every cell is checked before any is deployed, so that a refused one leaves nothing running.
    for cell in &cells {
        check_resumable(
            p,
            cell,
            &stack_env(p, cell, opts, &study_dir, FIRST_ROUTER_PORT),
            &study_dir,
        )?;
    }
    let mut pending: VecDeque<Cell> = cells.into();
    let mut running: Vec<Deployed> = Vec::new();
    let mut failed = Vec::new();
    loop {
        while running.len() < opts.parallel.max(1)
            && let Some(cell) = pending.pop_front()
        {
            let free_slot = (0..).find(|s| running.iter().all(|d| d.port_slot != *s)).unwrap_or(0);
            running.push(deploy(p, &cell, opts, &study_dir, free_slot)?);
        }
        if running.is_empty() {
            break;
        }
        std::thread::sleep(POLL);
        let mut still = Vec::new();
        for d in running {
            match look_at(p, &d, &study_dir) {
                Ok(CellState::Training) => still.push(d),
                Ok(CellState::Trained(stem)) => {
                    println!(
                        "{}: trained in {:.1} min on stack {}",
                        d.cell.run_name(p.name),
                        d.since.elapsed().as_secs_f64() / 60.0,
                        d.stack
                    );
                    remove(&d.stack);
                    trained(&d.cell, &stem)?;
                }
                Ok(CellState::Failed(why)) => {
                    println!("{}: failed: {why}", d.cell.run_name(p.name));
                    remove(&d.stack);
                    failed.push(d.cell.run_name(p.name));
                }
                Err(e) => {
                    // Docker did not answer this time: look again at the next poll.
                    tracing::warn!("looking at stack {}: {e:#}", d.stack);
                    still.push(d);
                }
            }
        }
        running = still;
    }
    if !failed.is_empty() {
        bail!(
            "{} cell(s) failed on the swarm: {}; run the study again to retry them",
            failed.len(),
            failed.join(", ")
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn opts() -> SwarmOptions {
        SwarmOptions {
            parallel: 2,
            actors: 2,
            image: "dynamite".into(),
        }
    }

    #[test]
    fn every_setting_the_study_gives_is_one_the_stack_reads_and_every_required_one_is_given() {
        let p = super::super::preset("smoke").expect("smoke");
        let cell = p.cells()[0].clone();
        let env = stack_env(&p, &cell, &opts(), Path::new("/abs/runs/study-smoke"), 17447);
        for (k, _) in &env {
            assert!(
                STACK_TEMPLATE.contains(&format!("${{{k}:")),
                "{k} is not read by deploy/stack.yml"
            );
        }
        // Every variable without a default (`${VAR:?...}`) is given.
        for required in STACK_TEMPLATE.split("${").skip(1).filter_map(|s| s.split_once(":?")) {
            let name = required.0;
            if !name.contains('}') {
                assert!(env.iter().any(|(k, _)| k == name), "{name} is required by the stack");
            }
        }
    }

    #[test]
    fn a_cells_stack_trains_the_configuration_the_study_trains_in_process() {
        let p = super::super::preset("pilot").expect("pilot");
        let cell = p.cells()[1].clone();
        let env: std::collections::BTreeMap<_, _> = stack_env(&p, &cell, &opts(), Path::new("/r/study-pilot"), 17447)
            .into_iter()
            .collect();
        let layers = super::super::training_layers(&p, &cell, None);
        let set = |key: &str| {
            layers
                .overrides
                .iter()
                .find_map(|o| o.strip_prefix(&format!("{key}=")).map(str::to_string))
                .unwrap_or_else(|| panic!("{key} not in the study's overrides"))
        };
        assert_eq!(
            (env["TASK"].as_str(), env["MODEL"].as_str()),
            (layers.task.as_str(), layers.model.as_str())
        );
        assert_eq!(env["N_ENVS"], set("ppo.n_envs"));
        assert_eq!(env["SEED"], set("train.seed"));
        assert_eq!(env["ITERATIONS"], set("train.iterations"));
        assert_eq!(env["CHECKPOINT_EVERY"], set("train.checkpoint_every"));
        assert_eq!(env["MINUTES"], set("train.minutes"));
        assert_eq!(
            (layers.gains.as_str(), layers.rewards.as_str()),
            ("train", "isaaclab"),
            "the stack's defaults"
        );
        assert_eq!(env["ACTOR_ENVS"], (p.n_envs / 2).to_string(), "the envs over 2 actors");
        assert_eq!(env["RUN"], "randomized-lstm-s1");
        assert_eq!(env["BUS"], "/r/study-pilot/randomized-lstm-s1/bus");
        assert_eq!(
            env["CONFIG"], "/work/runs/protocol.toml",
            "the protocol, as the learner sees it"
        );
        let smoke = super::super::preset("smoke").expect("smoke");
        let env = stack_env(&smoke, &smoke.cells()[0], &opts(), Path::new("/r"), 1);
        assert!(
            env.contains(&("CONFIG".into(), "/dev/null".into())),
            "no protocol: an empty layer"
        );
    }

    #[test]
    fn the_learner_of_a_cells_stack_resolves_the_configuration_the_in_process_study_trains() {
        let p = super::super::preset("pilot").expect("pilot");
        let dir = std::env::temp_dir().join(format!("dynamite-swarm-protocol-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let protocol = dir.join("protocol.toml");
        std::fs::write(&protocol, p.protocol).expect("protocol");
        // Cells of every model and every seed (the grid is seed-major).
        for cell in p.cells().into_iter().step_by(4) {
            let stack = stack_learner_layers(&stack_env(&p, &cell, &opts(), &dir, 17447))
                .expect("the stack's layers")
                .resolve_run()
                .expect("the stack's configuration");
            let study = super::super::training_layers(&p, &cell, Some(&protocol))
                .resolve_run()
                .expect("the study's");
            // The stack also says how the batch is split and how many threads an actor steps
            // with, which the single-process study has no use for.
            let mut stack = stack;
            stack.dist = study.dist.clone();
            stack.train.sim_threads = study.train.sim_threads;
            assert_eq!(stack, study, "{cell:?}");
            assert!(study.sim.task.randomization_curriculum.enabled && study.ppo.late_entropy.is_some());
        }
        std::fs::remove_dir_all(&dir).ok();
    }

    /// Writes the resolved `layers` as the run's `config.toml`, as a started run has it.
    fn write_config(run_dir: &Path, layers: &spec::Layers) {
        let config = layers.resolve_run().expect("config").to_toml().expect("toml");
        std::fs::write(run_dir.join("config.toml"), config).expect("write");
    }

    #[test]
    fn a_cell_started_with_another_configuration_is_refused_before_it_is_deployed() {
        let p = super::super::preset("smoke").expect("smoke");
        let cell = p.cells()[0].clone();
        let dir = std::env::temp_dir().join(format!("dynamite-swarm-resumable-{}", std::process::id()));
        let run_dir = dir.join(cell.id());
        std::fs::create_dir_all(run_dir.join("ckpt")).expect("dir");
        let env = stack_env(&p, &cell, &opts(), &dir, 17447);
        assert!(check_resumable(&p, &cell, &env, &dir).is_ok(), "nothing started yet");
        let in_process = super::super::training_layers(&p, &cell, None);
        write_config(&run_dir, &in_process);
        assert!(
            check_resumable(&p, &cell, &env, &dir).is_ok(),
            "no checkpoint yet: the learner starts afresh"
        );
        for file in ["v000010.json", "v000010.safetensors", "v000010.train.json"] {
            std::fs::write(run_dir.join("ckpt").join(file), b"").expect("checkpoint file");
        }
        let err = format!(
            "{:#}",
            check_resumable(&p, &cell, &env, &dir).expect_err("another configuration")
        );
        assert!(err.contains("move") && err.contains("--actors"), "{err}");
        write_config(&run_dir, &stack_learner_layers(&env).expect("layers"));
        assert!(
            check_resumable(&p, &cell, &env, &dir).is_ok(),
            "the stack's own run resumes"
        );
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn stack_names_use_only_dockers_characters() {
        let cell = Cell {
            task: "randomized",
            model: "seq_len_16",
            seed: 46,
        };
        let name = stack_name("paper", &cell);
        assert_eq!(name, "dyn-paper-randomized-seq_len_16-s46");
        assert!(format!("{name}_evaluator").len() <= 63, "Docker's name limit");
    }
}
