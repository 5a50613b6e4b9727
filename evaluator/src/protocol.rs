//! The evaluation settings every protocol starts from: the walking criterion's in-distribution
//! task (nominal dynamics, no noise, no pushes, forward commands of 0.5-1.0 m/s held for the
//! episode) and the "walks under randomization" task on top of it. `dynamite eval`, the suite
//! and the study read them here.

use sim::SimConfig;
use sim::config::RandomizationConfig;

/// The walking-criterion evaluation settings applied to a task config.
pub fn in_distribution(mut cfg: SimConfig) -> SimConfig {
    cfg.task.observation.noise = false;
    cfg.task.randomization = RandomizationConfig::default();
    cfg.task.pushes.enabled = false;
    cfg.task.reset.stagger_first_episode = false;
    let c = &mut cfg.task.commands;
    c.lin_vel_x = [0.5, 1.0];
    c.lin_vel_y = [0.0, 0.0];
    c.ang_vel_z = [0.0, 0.0];
    c.heading_fraction = 0.0;
    c.standing_fraction = 0.0;
    c.resample_s = cfg.task.episode_length_s + 1.0;
    cfg
}

/// The "walks under randomization" settings: the in-distribution commands and no noise, the
/// `randomized` task's full dynamics ranges, and (with `pushes`) random pushes of U(0.5, 2.0) m/s
/// every 5-10 s.
pub fn under_randomization(task: SimConfig, pushes: bool) -> anyhow::Result<SimConfig> {
    let mut cfg = in_distribution(task);
    cfg.task.randomization = spec::task_randomization("randomized")?;
    cfg.task.randomization_curriculum.enabled = false;
    let p = &mut cfg.task.pushes;
    p.enabled = pushes;
    p.magnitude = [0.5, 2.0];
    p.scheduled_steps = vec![];
    p.interval_s = [5.0, 10.0];
    // Whatever regime the training used late: the criterion's pushes are these.
    p.late = None;
    Ok(cfg)
}
