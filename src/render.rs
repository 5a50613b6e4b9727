//! `dynamite sim render`: draws a rollout as a capsule figure, side view (x-z) and front view
//! (y-z) next to each other, following the robot, into a GIF and a PNG of the last frame.

use anyhow::Context;
use plotters::prelude::*;
use rapier3d::prelude::{Pose, Vector};
use sim::VecEnv;

use crate::sim_rollout::{RolloutArgs, rollout};

/// One drawable primitive in world coordinates.
#[derive(Debug, Clone)]
enum Prim {
    Segment { a: Vector, b: Vector, radius: f32 },
    Ball { c: Vector, radius: f32 },
    Quad { corners: Vec<Vector> },
}

/// A frame: the primitives of env 0 and its base position.
#[derive(Debug, Clone)]
struct Frame {
    prims: Vec<Prim>,
    base: Vector,
    /// Heading of the base: views are drawn in the robot's yaw frame.
    yaw: f32,
    step: usize,
}

fn capture(venv: &VecEnv, step: usize) -> Frame {
    let env = &venv.envs()[0];
    let w = env.world();
    let mut prims = Vec::new();
    for part in w.parts() {
        let pose: Pose = w.collider_pose(part.collider);
        let shape = w.collider(part.collider).shape();
        if let Some(b) = shape.as_ball() {
            prims.push(Prim::Ball {
                c: pose.translation,
                radius: b.radius,
            });
        } else if let Some(c) = shape.as_capsule() {
            prims.push(Prim::Segment {
                a: pose * c.segment.a,
                b: pose * c.segment.b,
                radius: c.radius,
            });
        } else if let Some(cu) = shape.as_cuboid() {
            let h = cu.half_extents;
            let corners = [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
                .iter()
                .map(|(sx, sy)| pose * Vector::new(sx * h.x, sy * h.y, -h.z))
                .collect();
            prims.push(Prim::Quad { corners });
        }
    }
    let fwd = w.base_pose().rotation * Vector::X;
    Frame {
        prims,
        base: w.base_pose().translation,
        yaw: fwd.y.atan2(fwd.x),
        step,
    }
}

const W: u32 = 900;
const H: u32 = 450;
const PX_PER_M: f32 = 300.0;

/// Projects world point `p` into the pixel space of panel `panel` (0 side, 1 front), in the
/// yaw frame of the robot at `center`.
fn project(p: Vector, center: Vector, yaw: f32, panel: u32) -> (i32, i32) {
    let (dx, dy) = (p.x - center.x, p.y - center.y);
    let forward = dx * yaw.cos() + dy * yaw.sin();
    let left = -dx * yaw.sin() + dy * yaw.cos();
    let horizontal = if panel == 0 { forward } else { left };
    let x = (panel * W / 2) as f32 + W as f32 / 4.0 + horizontal * PX_PER_M * if panel == 0 { 1.0 } else { -1.0 };
    let y = H as f32 - 40.0 - p.z * PX_PER_M;
    (x as i32, y as i32)
}

fn draw_frame<DB: DrawingBackend>(root: &DrawingArea<DB, plotters::coord::Shift>, frame: &Frame) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e}"))?;
    let ground_y = H as i32 - 40;
    let grey = RGBColor(150, 150, 150);
    root.draw(&PathElement::new(
        vec![(0, ground_y), (W as i32, ground_y)],
        grey.stroke_width(2),
    ))
    .map_err(|e| anyhow::anyhow!("{e}"))?;
    root.draw(&PathElement::new(
        vec![(W as i32 / 2, 0), (W as i32 / 2, H as i32)],
        grey.stroke_width(1),
    ))
    .map_err(|e| anyhow::anyhow!("{e}"))?;
    let color = RGBColor(40, 90, 160);
    for panel in 0..2u32 {
        for prim in &frame.prims {
            match prim {
                Prim::Segment { a, b, radius } => {
                    let w = (2.0 * radius * PX_PER_M).max(1.0) as u32;
                    let (pa, pb) = (
                        project(*a, frame.base, frame.yaw, panel),
                        project(*b, frame.base, frame.yaw, panel),
                    );
                    root.draw(&PathElement::new(vec![pa, pb], color.mix(0.8).stroke_width(w)))
                        .map_err(|e| anyhow::anyhow!("{e}"))?;
                    for p in [pa, pb] {
                        root.draw(&Circle::new(p, (w / 2) as i32, color.mix(0.8).filled()))
                            .map_err(|e| anyhow::anyhow!("{e}"))?;
                    }
                }
                Prim::Ball { c, radius } => {
                    let p = project(*c, frame.base, frame.yaw, panel);
                    root.draw(&Circle::new(p, (radius * PX_PER_M) as i32, color.mix(0.8).filled()))
                        .map_err(|e| anyhow::anyhow!("{e}"))?;
                }
                Prim::Quad { corners } => {
                    let pts: Vec<(i32, i32)> = corners
                        .iter()
                        .map(|c| project(*c, frame.base, frame.yaw, panel))
                        .collect();
                    root.draw(&Polygon::new(pts, RGBColor(200, 80, 40).filled()))
                        .map_err(|e| anyhow::anyhow!("{e}"))?;
                }
            }
        }
    }
    // A progress bar at the top stands in for a time label (no font is needed).
    let progress = (frame.step % 1000) as i32 * (W as i32 - 20) / 1000;
    root.draw(&Rectangle::new(
        [(10, 8), (10 + progress, 14)],
        RGBColor(60, 160, 60).filled(),
    ))
    .map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(())
}

/// Runs the rollout and writes `render.gif` and `last.png` into its run directory.
pub fn render(args: &RolloutArgs, every: usize) -> anyhow::Result<()> {
    let mut frames = Vec::new();
    let every = every.max(1);
    let mut record = |t: usize, venv: &VecEnv| {
        if t.is_multiple_of(every) {
            frames.push(capture(venv, t));
        }
    };
    rollout(args, Some(&mut record))?;
    let dir = args.out_dir("rollout")?;
    let gif = dir.join("render.gif");
    let delay_ms = (20 * every) as u32;
    {
        let root = BitMapBackend::gif(&gif, (W, H), delay_ms)
            .context("creating gif")?
            .into_drawing_area();
        for f in &frames {
            draw_frame(&root, f)?;
            root.present().map_err(|e| anyhow::anyhow!("{e}"))?;
        }
    }
    if let Some(last) = frames.last() {
        let png = dir.join("last.png");
        let root = BitMapBackend::new(&png, (W, H)).into_drawing_area();
        draw_frame(&root, last)?;
        root.present().map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    println!(
        "wrote {} ({} frames, side view left, front view right)",
        gif.display(),
        frames.len()
    );
    Ok(())
}
