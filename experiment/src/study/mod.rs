//! The study (`dynamite study --preset pilot|paper`): trains and evaluates a grid of runs (models x seeds x
//! tasks), then writes the study report. Every stage is resumable and skips what is done: a run
//! whose newest checkpoint has reached the budget is not trained again, a partly trained one is
//! resumed exactly from its checkpoint, and an evaluation whose JSON exists is not rerun. So the
//! same command continues an interrupted study, on this machine or on another that has the
//! study directory.
//!
//! Layout: `runs/study-<preset>/<task>-<model>-s<seed>/` per run (the `train` layout, plus
//! `eval/id.json`, `eval/all/` and `eval/representation/`), and `runs/study-<preset>/report/`
//! with `study.json`, `report.md` and the figures (PNG and SVG).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;

pub mod report;
pub mod swarm;
pub use report::write_report;
pub use swarm::SwarmOptions;

/// Every study run saves a checkpoint this often (iterations).
const CHECKPOINT_EVERY: u64 = 20;

/// What `dynamite study` does.
#[derive(Debug, Clone)]
pub struct StudyRun {
    /// `pilot`: MLP, LSTM and DynaMITE x 3 seeds on `randomized` at the budget after which the
    /// MLP and the LSTM walked under randomization with pushes (43.0 M env steps each, with the gate's protocol); `paper`: the study's protocol (4 encoders x 10 seeds, 8
    /// ablations x 5 seeds, 50 M env steps each), meant for many actor machines.
    pub preset: String,
    /// Print the grid and its estimated cost; run nothing.
    pub dry_run: bool,
    /// Only write the report from what has been trained and evaluated so far.
    pub report_only: bool,
    /// Start even though the estimated cost exceeds a day of this machine (the `paper` preset).
    pub yes: bool,
    /// Simulation threads for the evaluations.
    pub threads: usize,
    /// Train and evaluate only these models of the grid (empty: all of them); the report covers
    /// every run of the preset that has been evaluated. So the cheaper arms' seeds can be trained
    /// before an expensive arm's first.
    pub models: Vec<String>,
    /// The build recorded in the training runs' metrics.
    pub build: String,
    /// Train the cells side by side on the Docker Swarm this machine manages, each as its own
    /// stack (`None`: one after another in this process).
    pub swarm: Option<SwarmOptions>,
}

/// A study grid and its budgets.
#[derive(Debug, Clone)]
pub struct Preset {
    /// Preset name (the study directory is `runs/study-<name>`).
    pub name: &'static str,
    /// Models with their training seeds.
    pub groups: Vec<(&'static str, Vec<u64>)>,
    /// Task presets.
    pub tasks: Vec<&'static str>,
    /// Envs per run.
    pub n_envs: usize,
    /// PPO iterations per run (24 steps per env each).
    pub iterations: u64,
    /// Episodes per sweep level and push magnitude.
    pub episodes_per_level: usize,
    /// Episodes of the in-distribution evaluation.
    pub id_episodes: usize,
    /// Evaluation seed (the same for every checkpoint).
    pub eval_seed: u64,
    /// The training protocol every run of the grid is trained by, as a TOML layer over the task
    /// and model presets (written to `runs/study-<name>/protocol.toml`; empty: the presets alone).
    /// Evaluations use the task as its preset defines it, without this layer.
    pub protocol: &'static str,
}

/// The protocol the gate found for training on `randomized` (docs/runs/LEDGER.md), one rule for
/// every arm: the randomization ranges and the push magnitudes grow from the nominal point to the
/// task's full width as the runs walk, the entropy coefficient drops from 0.01 to 0.002 once
/// the curriculum has reached scale 0.9, the adaptive learning rate stays in [1e-5, 1e-3], and
/// after 36.9 M env steps (the budget the MLP walked under randomization with) pushes come
/// harder and more often (`task.pushes.late`: U(0.5, 2.5) m/s every 2.5-5 s instead of
/// U(0.5, 2.0) every 5-10 s). Why the last: the walking policies fell mostly to the top third
/// of the evaluation's push range, and 6 M more env steps at the task's own pushes did not
/// change that (the LSTM's push survival fell from 65 % to 53 %); 3 M env steps under the late
/// regime took the MLP from 76.5 % to 88.5 % (docs/runs/LEDGER.md, `gate-mlp-latepush`); they
/// did not move the study's LSTM (57-61 %, `gate-lstm-latepush`), and took ours, with the MLP's
/// networks as heads, from 68 % to 79-80.5 % (`gate-lstm-mlpheads`). The threshold is in env steps, so the
/// `paper` preset (4,096 envs) reaches it at iteration 375 of its 509, after 8x fewer updates
/// than the gate's 512-env runs had.
///
/// The rate's cap was first set for the attention models alone, after they failed without it
/// (BENCHMARKS.md, "learning-rate bound"); here it is one bound for every arm. It costs the MLP
/// and the LSTM next to nothing: their KL rule held them under 1e-3 in all but their first few
/// iterations (the MLP gate run exceeded it in 6 of 3,001 iterations, the LSTM's in 9 of 1,802,
/// all within the first 15).
pub const GATE_PROTOCOL: &str = "\
[task.randomization_curriculum]
enabled = true
scale_pushes = true

[ppo]
lr_bounds = [1e-5, 1e-3]

[ppo.late_entropy]
coef = 0.002
from_scale = 0.9

[task.pushes.late]
from_env_steps = 36864000
magnitude = [0.5, 2.5]
interval_s = [2.5, 5.0]
";

/// One run of the grid.
#[derive(Debug, Clone, PartialEq)]
pub struct Cell {
    /// Task preset.
    pub task: &'static str,
    /// Model preset.
    pub model: &'static str,
    /// Training seed.
    pub seed: u64,
}

impl Cell {
    /// The run's id (`<task>-<model>-s<seed>`): its directory under the study directory, and its
    /// run id on the bus of its stack.
    pub fn id(&self) -> String {
        format!("{}-{}-s{}", self.task, self.model, self.seed)
    }

    /// Run name under `runs/`.
    pub fn run_name(&self, preset: &str) -> String {
        format!("study-{preset}/{}", self.id())
    }
}

pub use spec::{ABLATIONS, MAIN_MODELS};

/// The named preset.
pub fn preset(name: &str) -> anyhow::Result<Preset> {
    match name {
        "pilot" => Ok(Preset {
            name: "pilot",
            groups: ["mlp", "lstm", "dynamite"]
                .iter()
                .map(|&m| (m, vec![1, 2, 3]))
                .collect(),
            tasks: vec!["randomized"],
            // The budget after which both the MLP and the LSTM gate runs met both criteria: 3,000
            // iterations of 512 envs (36.9 M env steps) to walk, then 500 (6.1 M) under the
            // protocol's late pushes. The MLP met the pushed criterion 250 iterations in (88.5 %
            // of 200 episodes) and kept it at 500 (87.5 %); the LSTM reached it at 500 (80.0 %;
            // 79 % at 250). docs/runs/LEDGER.md, `gate-mlp-latepush`, `gate-lstm-mlpheads`.
            n_envs: 512,
            iterations: 3500,
            episodes_per_level: 6,
            // The walking criteria's own 100 episodes (the gate's `dynamite eval` drew other
            // seeds on 50 envs: the same criteria, other episodes).
            id_episodes: 100,
            eval_seed: 42,
            protocol: GATE_PROTOCOL,
        }),
        // Two MLP seeds on `flat` at a budget of minutes: a check that a study machine (or a
        // swarm) trains, evaluates and reports end to end, not a result.
        "smoke" => Ok(Preset {
            name: "smoke",
            groups: vec![("mlp", vec![1, 2])],
            tasks: vec!["flat"],
            n_envs: 64,
            iterations: 20,
            episodes_per_level: 1,
            id_episodes: 4,
            eval_seed: 42,
            protocol: "",
        }),
        // The study's seeds (main comparison and OOD sweeps 42-51, ablations 42-46), its
        // randomized task, and a budget a walking policy needs (the MLP walked on `flat` after
        // 7.4 M steps; 50 M is ~5x the study's 10 M and ~1/6 of the stock Isaac Lab recipe).
        "paper" => Ok(Preset {
            name: "paper",
            groups: MAIN_MODELS
                .iter()
                .map(|&m| (m, (42..=51).collect()))
                .chain(ABLATIONS.iter().map(|&m| (m, (42..=46).collect())))
                .collect(),
            tasks: vec!["randomized"],
            n_envs: 4096,
            iterations: 509,
            episodes_per_level: 50,
            id_episodes: 100,
            eval_seed: 42,
            protocol: GATE_PROTOCOL,
        }),
        other => anyhow::bail!("no study preset `{other}`: allowed pilot, paper, smoke"),
    }
}

impl Preset {
    /// Every run, in the order they are trained (seed-major, so a partial study has every model).
    pub fn cells(&self) -> Vec<Cell> {
        let max_seeds = self.groups.iter().map(|(_, s)| s.len()).max().unwrap_or(0);
        let mut cells = Vec::new();
        for &task in &self.tasks {
            for i in 0..max_seeds {
                for (model, seeds) in &self.groups {
                    if let Some(&seed) = seeds.get(i) {
                        cells.push(Cell { task, model, seed });
                    }
                }
            }
        }
        cells
    }

    /// The grid restricted to `models` (empty: the whole grid); a model the preset lacks is an
    /// error naming the ones it has.
    pub fn only(&self, models: &[String]) -> anyhow::Result<Preset> {
        let names: Vec<&str> = self.groups.iter().map(|(m, _)| *m).collect();
        if let Some(unknown) = models.iter().find(|m| !names.contains(&m.as_str())) {
            anyhow::bail!(
                "no model `{unknown}` in study preset `{}`: allowed {}",
                self.name,
                names.join(", ")
            );
        }
        let mut grid = self.clone();
        if !models.is_empty() {
            grid.groups.retain(|(m, _)| models.iter().any(|n| n == m));
        }
        Ok(grid)
    }

    /// Env steps of one run.
    pub fn env_steps_per_run(&self) -> u64 {
        self.n_envs as u64 * 24 * self.iterations
    }
}

/// Training cost on a 2-core machine, seconds per 1,000 env steps, split into the part actor
/// machines share (simulation and inference) and the part the learner does alone (the PPO
/// update). Measured on `randomized` with 512 envs and the study's protocol (medians of
/// iterations 3-7 of a 7-iteration `dynamite train` per model, idle AMD EPYC 2-core machine,
/// build `4244410`; BENCHMARKS.md, "Study cost"): MLP 1.95 s + 0.64 s per 12,288 steps, LSTM
/// 1.93 s + 0.54 s, DynaMITE 2.88 s + 10.3 s. The other attention models are costed as DynaMITE.
/// The LSTM's heads are the MLP's networks since: its figures are the MLP's times the ratios
/// measured on one AMD EPYC machine in the same hour (medians of 300 iterations of
/// `gate-lstm-mlpheads` and of the pilot's MLP: collection 1.47 s vs 1.29 s, update 1.12 s vs
/// 0.53 s per 12,288 env steps). The attention models' heads are the MLP's networks too: their
/// figures are the study-headed DynaMITE's times the ratios of the two head sizes measured on
/// one machine in the same quarter hour (medians of iterations 3-7 of two interleaved 7-iteration
/// runs each: collection 1.24 s vs 1.22 s, update 4.56 s vs 4.19 s per 12,288 env steps).
#[derive(Debug, Clone, Copy, PartialEq)]
struct StepCost {
    collect_s: f64,
    update_s: f64,
}

fn step_cost(model: &str) -> StepCost {
    match model {
        "mlp" => StepCost {
            collect_s: 0.159,
            update_s: 0.052,
        },
        "lstm" => StepCost {
            collect_s: 0.180,
            update_s: 0.111,
        },
        _ => StepCost {
            collect_s: 0.238,
            update_s: 0.912,
        },
    }
}

/// Estimated hours for training the whole grid, one run after another, with `actor_machines`
/// 2-core actor machines feeding one 2-core learner under synchronous PPO: the collection
/// spreads over the actors, the update does not.
pub fn estimated_hours(p: &Preset, actor_machines: f64) -> f64 {
    let thousands = p.env_steps_per_run() as f64 / 1e3;
    p.cells()
        .iter()
        .map(|c| {
            let cost = step_cost(c.model);
            thousands * (cost.collect_s / actor_machines + cost.update_s)
        })
        .sum::<f64>()
        / 3600.0
}

/// The cost estimate's one-line summary.
fn cost_line(p: &Preset) -> String {
    let one = estimated_hours(p, 1.0);
    let many = estimated_hours(p, 32.0);
    format!(
        "estimated training cost: {one:.1} h on one 2-core machine; {many:.1} h with 32 actor machines \
         feeding one learner ({:.0} % of that is the learner's PPO update, which more actors do not \
         shorten); evaluation adds {} episodes per run",
        100.0 * estimated_hours(p, f64::INFINITY) / many,
        (31 + 7) * p.episodes_per_level + p.id_episodes
    )
}

fn print_plan(p: &Preset) {
    let cells = p.cells();
    println!(
        "study `{}`: {} runs ({} tasks), {} envs x 24 steps x {} iterations = {:.1} M env steps each",
        p.name,
        cells.len(),
        p.tasks.len(),
        p.n_envs,
        p.iterations,
        p.env_steps_per_run() as f64 / 1e6
    );
    for (model, seeds) in &p.groups {
        println!("  {model:>14}: seeds {seeds:?}");
    }
    println!("{}", cost_line(p));
}

/// The newest checkpoint's iteration of run directory `dir`, if any.
fn trained_iterations(dir: &Path) -> anyhow::Result<Option<(u64, PathBuf)>> {
    let Some(stem) = learner::latest_checkpoint(&dir.join("ckpt"))? else {
        return Ok(None);
    };
    let it = learner::checkpoint_iteration(&stem).with_context(|| format!("checkpoint name {}", stem.display()))?;
    Ok(Some((it, stem)))
}

/// The newest checkpoint of run directory `dir` if it has reached the budget of `p`, with its
/// iteration.
fn finished(p: &Preset, dir: &Path) -> anyhow::Result<Option<(u64, PathBuf)>> {
    Ok(trained_iterations(dir)?.filter(|(it, _)| *it >= p.iterations))
}

/// The layers a cell's checkpoints are evaluated with: the task as its preset defines it and the
/// cell's model, budget and seed.
fn config_layers(p: &Preset, cell: &Cell) -> spec::Layers {
    spec::Layers {
        task: cell.task.into(),
        gains: "train".into(),
        rewards: "isaaclab".into(),
        model: cell.model.into(),
        config: None,
        overrides: vec![
            format!("ppo.n_envs={}", p.n_envs),
            format!("train.seed={}", cell.seed),
            format!("train.iterations={}", p.iterations),
            format!("train.checkpoint_every={CHECKPOINT_EVERY}"),
            "train.minutes=0".into(),
        ],
    }
}

/// The study directory of preset `p` (`runs/study-<name>`).
fn study_dir(p: &Preset) -> PathBuf {
    PathBuf::from("runs").join(format!("study-{}", p.name))
}

/// Writes the preset's training protocol into the study directory; returns its path (`None`
/// for a preset without one).
fn write_protocol(p: &Preset) -> anyhow::Result<Option<PathBuf>> {
    if p.protocol.is_empty() {
        return Ok(None);
    }
    let dir = study_dir(p);
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let path = dir.join("protocol.toml");
    learner::trainer::write_atomic(&path, p.protocol.as_bytes())?;
    Ok(Some(path))
}

/// The layers a cell is trained with: its evaluation layers and the study's protocol.
fn training_layers(p: &Preset, cell: &Cell, protocol: Option<&Path>) -> spec::Layers {
    spec::Layers {
        config: protocol.map(Path::to_path_buf),
        ..config_layers(p, cell)
    }
}

/// Trains one cell to the budget (fresh, resumed, or skipped when done); returns its final stem.
fn train_cell(p: &Preset, cell: &Cell, protocol: Option<&Path>, build: &str) -> anyhow::Result<PathBuf> {
    let name = cell.run_name(p.name);
    let dir = PathBuf::from("runs").join(&name);
    if let Some((it, stem)) = finished(p, &dir)? {
        println!("{name}: trained ({it} iterations), skipped");
        return Ok(stem);
    }
    let resume = trained_iterations(&dir)?.is_some();
    println!("{name}: {}", if resume { "resuming" } else { "training" });
    crate::train::run(&crate::train::TrainRun {
        layers: training_layers(p, cell, protocol),
        runs_dir: PathBuf::from("runs"),
        run: name.clone(),
        resume,
        build: build.into(),
    })?;
    trained_iterations(&dir)?
        .map(|(_, stem)| stem)
        .with_context(|| format!("{name}: no checkpoint after training"))
}

fn evaluate_cell(p: &Preset, cell: &Cell, stem: &Path, threads: usize) -> anyhow::Result<()> {
    let cfg = config_layers(p, cell);
    let sim_id = cfg.sim_identity();
    let eval_dir = stem
        .parent()
        .and_then(Path::parent)
        .context("checkpoint outside a run directory")?
        .join("eval");
    std::fs::create_dir_all(&eval_dir)?;
    let id_path = eval_dir.join("id.json");
    if !evaluated(&id_path, stem, p.id_episodes) {
        let mut driver = actor::CheckpointDriver::load(stem, &sim_id, 1)?;
        let mut id =
            evaluator::walking::evaluate(&mut driver, cfg.resolve()?, p.id_episodes, 24, p.eval_seed, threads)?;
        id.under_randomization = Some(evaluator::walking::evaluate_under_randomization(
            &mut driver,
            cfg.resolve()?,
            p.id_episodes,
            24,
            p.eval_seed,
            threads,
        )?);
        learner::trainer::write_atomic(&id_path, &spec::json::pretty(&id))?;
    }
    for suite in ["all", "representation"] {
        let out = eval_dir.join(suite);
        if out.join("suite.json").exists() || (suite == "representation" && cell.model == "mlp") {
            continue;
        }
        let mut driver = actor::CheckpointDriver::load(stem, &sim_id, 1)?;
        let t0 = Instant::now();
        evaluator::suite::run_suite(
            &mut driver,
            cfg.resolve()?,
            suite,
            p.episodes_per_level,
            p.eval_seed,
            threads,
            &stem.display().to_string(),
            &out,
        )?;
        println!(
            "{}: suite {suite} in {:.0} s",
            cell.run_name(p.name),
            t0.elapsed().as_secs_f64()
        );
    }
    Ok(())
}

/// Whether `id_path` holds the in-distribution evaluation of checkpoint `stem` over `episodes`
/// episodes (one of another checkpoint or size, e.g. from before a budget changed, is redone).
fn evaluated(id_path: &Path, stem: &Path, episodes: usize) -> bool {
    let version = learner::checkpoint_iteration(stem);
    let Some(saved) = std::fs::read(id_path)
        .ok()
        .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
    else {
        return false;
    };
    saved["episodes"].as_u64() == Some(episodes as u64) && saved["policy_version"].as_u64() == version
}

/// Runs `dynamite study`.
pub fn run(args: &StudyRun) -> anyhow::Result<()> {
    let p = preset(&args.preset)?;
    let grid = p.only(&args.models)?;
    print_plan(&grid);
    if args.dry_run {
        return Ok(());
    }
    if args.report_only {
        println!("wrote {}", write_report(&p)?.display());
        return Ok(());
    }
    if estimated_hours(&grid, 1.0) > 24.0 && !args.yes {
        anyhow::bail!("this preset costs more than a day of this machine: pass --yes to start it");
    }
    let t0 = Instant::now();
    let protocol = write_protocol(&p)?;
    match &args.swarm {
        None => {
            for cell in grid.cells() {
                let stem = train_cell(&p, &cell, protocol.as_deref(), &args.build)?;
                evaluate_cell(&p, &cell, &stem, args.threads)?;
                // The report is rewritten after every run, so a partial study always has one.
                write_report(&p)?;
            }
        }
        Some(opts) => {
            let mut to_train = Vec::new();
            for cell in grid.cells() {
                let dir = PathBuf::from("runs").join(cell.run_name(p.name));
                match finished(&p, &dir)? {
                    Some((it, stem)) => {
                        println!("{}: trained ({it} iterations), skipped", cell.run_name(p.name));
                        evaluate_cell(&p, &cell, &stem, args.threads)?;
                    }
                    None => to_train.push(cell),
                }
            }
            write_report(&p)?;
            swarm::train_cells(&p, to_train, opts, |cell, stem| {
                evaluate_cell(&p, cell, stem, args.threads)?;
                write_report(&p).map(|_| ())
            })?;
        }
    }
    let root = write_report(&p)?;
    let which = if args.models.is_empty() {
        String::new()
    } else {
        format!(" ({})", args.models.join(", "))
    };
    println!(
        "study `{}`{which} done in {:.1} h: {}",
        p.name,
        t0.elapsed().as_secs_f64() / 3600.0,
        root.display()
    );
    println!(
        "take a policy out of the project (ONNX, deploy spec, the robot as MJCF): dynamite export --ckpt \
         runs/<run>/ckpt/vNNNNNN --out runs/<run>/export --mjcf"
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_evaluation_of_another_checkpoint_or_size_is_redone() {
        let dir = std::env::temp_dir().join(format!("study-evaluated-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let id = dir.join("id.json");
        let stem = dir.join("ckpt").join("v003500");
        assert!(!evaluated(&id, &stem, 100), "none yet");
        std::fs::write(&id, r#"{"episodes": 100, "policy_version": 3500}"#).expect("write");
        assert!(evaluated(&id, &stem, 100));
        assert!(!evaluated(&id, &stem, 24), "another size");
        assert!(
            !evaluated(&id, &dir.join("ckpt").join("v003250"), 100),
            "another checkpoint"
        );
        std::fs::write(&id, "{").expect("write");
        assert!(!evaluated(&id, &stem, 100), "unreadable");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_grid_restricted_to_some_models_keeps_their_seeds_and_refuses_unknown_ones() {
        let p = preset("pilot").expect("pilot");
        let grid = p.only(&["lstm".into(), "mlp".into()]).expect("known models");
        let cells: Vec<_> = grid.cells().iter().map(|c| (c.model, c.seed)).collect();
        assert_eq!(
            cells,
            [
                ("mlp", 1),
                ("lstm", 1),
                ("mlp", 2),
                ("lstm", 2),
                ("mlp", 3),
                ("lstm", 3)
            ]
        );
        assert_eq!(p.only(&[]).expect("all").cells(), p.cells());
        let err = p.only(&["transformer".into()]).expect_err("not in the pilot");
        assert!(err.to_string().contains("allowed mlp, lstm, dynamite"), "{err}");
    }

    #[test]
    fn the_pilot_grid_is_three_models_by_three_seeds_seed_major() {
        let p = preset("pilot").expect("pilot");
        let cells = p.cells();
        assert_eq!(cells.len(), 9);
        assert_eq!(
            cells[..3].iter().map(|c| (c.model, c.seed)).collect::<Vec<_>>(),
            [("mlp", 1), ("lstm", 1), ("dynamite", 1)]
        );
        assert_eq!(cells[0].run_name("pilot"), "study-pilot/randomized-mlp-s1");
        assert_eq!(
            p.env_steps_per_run(),
            43_008_000,
            "the gate's budget, late pushes included"
        );
        assert_eq!(p.protocol, GATE_PROTOCOL);
    }

    /// The gate protocol written to `protocol.toml` in a fresh temporary directory (returned
    /// with the file's path), as `write_protocol` writes it into a study directory.
    fn gate_protocol_file(name: &str) -> (PathBuf, PathBuf) {
        let dir = std::env::temp_dir().join(format!("dynamite-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let path = dir.join("protocol.toml");
        std::fs::write(&path, GATE_PROTOCOL).expect("protocol");
        (dir, path)
    }

    #[test]
    fn the_gate_protocol_trains_every_arm_by_one_rule() {
        let (dir, path) = gate_protocol_file("protocol");
        let p = preset("paper").expect("paper");
        let mut seen = Vec::new();
        for cell in p.cells().into_iter().filter(|c| c.seed == 42) {
            let cfg = training_layers(&p, &cell, Some(&path)).resolve_run().expect("config");
            let rule = (
                cfg.ppo.lr_bounds,
                cfg.ppo.entropy_coef,
                cfg.ppo.late_entropy,
                cfg.sim.task.randomization_curriculum.enabled,
                cfg.sim.task.randomization_curriculum.scale_pushes,
                cfg.sim.task.pushes.late,
                // The policy and value networks: the MLP's, or every other arm's heads.
                if cfg.model.kind == policy::ModelKind::Mlp {
                    cfg.model.hidden.clone()
                } else {
                    cfg.model.head_hidden_sizes()
                },
            );
            assert_eq!(rule.0, [1e-5, 1e-3], "{}: the rate's bounds", cell.model);
            assert_eq!(rule.6, [256, 256, 128], "{}: the heads", cell.model);
            assert!(rule.3 && rule.4, "{}: the curriculum", cell.model);
            let late = rule.5.expect("the late push regime");
            assert_eq!(
                (late.from_env_steps, late.magnitude, late.interval_s),
                (36_864_000, [0.5, 2.5], [2.5, 5.0]),
                "{}: the late pushes",
                cell.model
            );
            seen.push((cell.model, format!("{rule:?}")));
        }
        assert_eq!(seen.len(), MAIN_MODELS.len() + ABLATIONS.len());
        assert!(
            seen.windows(2).all(|w| w[0].1 == w[1].1),
            "one rule for every arm: {seen:#?}"
        );
        std::fs::remove_dir_all(&dir).ok();
    }

    /// The pilot's first LSTM and DynaMITE seeds are the gate runs trained by its protocol (the
    /// ledger's `gate-lstm-mlpheads`, `gate-dynamite-mlpheads`): copied into the study directory,
    /// the study resumes them, so each cell's configuration is the committed one.
    #[test]
    fn the_pilots_first_seeds_resume_the_gate_runs_they_continue() {
        let (dir, path) = gate_protocol_file("pilot-cells");
        let p = preset("pilot").expect("pilot");
        let checkpoints = Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/checkpoints");
        for (model, run) in [("lstm", "gate-lstm-mlpheads"), ("dynamite", "gate-dynamite-mlpheads")] {
            let cell = Cell {
                task: "randomized",
                model,
                seed: 1,
            };
            let cfg = training_layers(&p, &cell, Some(&path)).resolve_run().expect("config");
            cfg.check_resume(&checkpoints.join(run))
                .unwrap_or_else(|e| panic!("{run}: {e:#}"));
        }
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn the_paper_grid_has_the_studys_seeds_and_every_ablation() {
        let p = preset("paper").expect("paper");
        assert_eq!(p.cells().len(), 4 * 10 + 8 * 5);
        assert!(estimated_hours(&p, 1.0) > 24.0, "the paper preset asks for --yes");
        assert!(preset("huge").is_err());
    }

    #[test]
    fn more_actor_machines_shorten_the_collection_but_not_the_update() {
        let p = preset("paper").expect("paper");
        let (one, many, update_only) = (
            estimated_hours(&p, 1.0),
            estimated_hours(&p, 32.0),
            estimated_hours(&p, f64::INFINITY),
        );
        assert!(one > many && many > update_only && update_only > 0.0);
        // Each DynaMITE-like run spends ~74 % of its single-machine time in the update, so no
        // number of actors takes the grid below ~3/4 of its one-machine cost.
        assert!(update_only / one > 0.6, "{update_only} of {one}");
    }
}
