//! `dynamite study`: the flags of the study grid (`experiment::study`).

/// Arguments of `dynamite study`.
#[derive(Debug, clap::Args)]
pub struct StudyArgs {
    /// `pilot`: MLP, LSTM and DynaMITE x 3 seeds on `randomized` at the budget after which the
    /// MLP and the LSTM walked under randomization with pushes (43.0 M env steps each, with the gate's protocol); `paper`: the study's protocol (4 encoders x 10 seeds, 8
    /// ablations x 5 seeds, 50 M env steps each), meant for many actor machines; `smoke`: two
    /// MLP seeds on `flat` in minutes, a check that a machine or a swarm runs a study end to end.
    #[arg(long, value_parser = ["pilot", "paper", "smoke"])]
    preset: String,
    /// Print the grid and its estimated cost; run nothing.
    #[arg(long)]
    dry_run: bool,
    /// Only write the report from what has been trained and evaluated so far.
    #[arg(long)]
    report_only: bool,
    /// Start even though the estimated cost exceeds a day of this machine (the `paper` preset).
    #[arg(long)]
    yes: bool,
    /// Simulation threads for the evaluations.
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Train and evaluate only these models of the grid, comma-separated (e.g. `mlp,lstm`: the
    /// cheaper arms' seeds before DynaMITE's first); the report covers every evaluated run.
    #[arg(long, value_delimiter = ',')]
    models: Vec<String>,
    /// Train the cells side by side on the Docker Swarm this machine manages: each cell its own
    /// stack of `deploy/stack.yml` (router, learner, actors, its own credentials), writing into
    /// the study directory here; evaluation and the report run here as each cell finishes.
    #[arg(long)]
    swarm: bool,
    /// With `--swarm`: cells trained at once.
    #[arg(long, default_value_t = 2, requires = "swarm")]
    parallel: usize,
    /// With `--swarm`: actor replicas per cell (its envs are split between them).
    #[arg(long, default_value_t = 2, requires = "swarm")]
    actors: usize,
    /// With `--swarm`: the image the services run (it must be on every node).
    #[arg(long, default_value = "dynamite", requires = "swarm")]
    image: String,
}

/// Runs `dynamite study`.
pub fn run(args: &StudyArgs) -> anyhow::Result<()> {
    experiment::study::run(&experiment::study::StudyRun {
        preset: args.preset.clone(),
        dry_run: args.dry_run,
        report_only: args.report_only,
        yes: args.yes,
        threads: args.threads,
        models: args.models.clone(),
        build: env!("DYNAMITE_BUILD").into(),
        swarm: args.swarm.then(|| experiment::study::SwarmOptions {
            parallel: args.parallel,
            actors: args.actors,
            image: args.image.clone(),
        }),
    })
}
