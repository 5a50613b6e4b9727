//! The ground under each env: a flat plane, or a heightfield tile (rough patches, slopes,
//! stairs) whose difficulty follows a level curriculum.
//!
//! Heights are stored row-major over a square tile centred on the origin, x along columns and
//! y along rows. Rapier's heightfield is y-up; `collider_builder` rotates it so that it is z-up
//! and its local axes match this layout, and `height_at` answers in the same frame (a test drops
//! a ball on the tile to check both agree).

use std::sync::Arc;

use rand::Rng;
use rapier3d::parry::utils::Array2;
use rapier3d::prelude::*;
use serde::{Deserialize, Serialize};

use crate::config::TerrainConfig;

/// Kinds of terrain tile.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TileKind {
    /// Random bumps.
    Rough,
    /// A pyramid slope going up away from the centre.
    SlopeUp,
    /// A pyramid slope going down away from the centre.
    SlopeDown,
    /// Stairs going up away from the centre.
    StairsUp,
    /// Stairs going down away from the centre.
    StairsDown,
}

impl TileKind {
    /// All kinds, in curriculum column order.
    pub const ALL: [TileKind; 5] = [
        Self::Rough,
        Self::SlopeUp,
        Self::SlopeDown,
        Self::StairsUp,
        Self::StairsDown,
    ];
}

/// The ground of one env.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub enum Ground {
    /// The plane z = 0.
    Flat,
    /// A heightfield tile.
    Tile(Arc<HeightTile>),
}

/// A square heightfield tile centred on the origin.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct HeightTile {
    /// Kind of tile.
    pub kind: TileKind,
    /// Curriculum level.
    pub level: u32,
    /// Samples per side.
    pub n: usize,
    /// Side length in metres.
    pub size_m: f32,
    /// Heights, row-major: `heights[row * n + col]`, row along +y, col along +x.
    pub heights: Vec<f32>,
}

impl HeightTile {
    /// Generates a tile of `kind` at `level` (0 = easiest).
    pub fn generate(kind: TileKind, level: u32, cfg: &TerrainConfig, rng: &mut impl Rng) -> Self {
        let difficulty = if cfg.n_levels > 1 {
            level as f32 / (cfg.n_levels - 1) as f32
        } else {
            1.0
        };
        let n = (cfg.tile_size_m / cfg.cell_size_m).round() as usize + 1;
        let half = cfg.tile_size_m / 2.0;
        let coord = |i: usize| i as f32 * cfg.cell_size_m - half;
        let mut heights = vec![0.0; n * n];
        // A flat square in the middle keeps the spawn point well defined.
        let spawn_half = 1.0;
        for row in 0..n {
            for col in 0..n {
                let (x, y) = (coord(col), coord(row));
                let r = x.abs().max(y.abs());
                let out = (r - spawn_half).max(0.0);
                heights[row * n + col] = match kind {
                    TileKind::Rough => 0.0,
                    TileKind::SlopeUp => out * cfg.max_slope * difficulty,
                    TileKind::SlopeDown => -out * cfg.max_slope * difficulty,
                    TileKind::StairsUp | TileKind::StairsDown => {
                        let step_h = 0.05 + (cfg.max_step_height_m - 0.05) * difficulty;
                        let steps = (out / 0.3).ceil();
                        let sign = if kind == TileKind::StairsUp { 1.0 } else { -1.0 };
                        sign * steps * step_h
                    }
                };
            }
        }
        if kind == TileKind::Rough {
            let amp = 0.02 + (cfg.max_roughness_m - 0.02) * difficulty;
            for h in heights.iter_mut() {
                *h = rng.random_range(-amp / 2.0..=amp / 2.0);
            }
        }
        Self {
            kind,
            level,
            n,
            size_m: cfg.tile_size_m,
            heights,
        }
    }

    fn cell(&self) -> f32 {
        self.size_m / (self.n - 1) as f32
    }

    /// Terrain height under (x, y), bilinear over the cell's samples (clamped at the edges).
    pub fn height_at(&self, x: f32, y: f32) -> f32 {
        let half = self.size_m / 2.0;
        let fx = ((x + half) / self.cell()).clamp(0.0, (self.n - 1) as f32 - 1e-4);
        let fy = ((y + half) / self.cell()).clamp(0.0, (self.n - 1) as f32 - 1e-4);
        let (c, r) = (fx.floor() as usize, fy.floor() as usize);
        let (tx, ty) = (fx - c as f32, fy - r as f32);
        let h = |r: usize, c: usize| self.heights[r * self.n + c];
        let top = h(r, c) * (1.0 - tx) + h(r, c + 1) * tx;
        let bottom = h(r + 1, c) * (1.0 - tx) + h(r + 1, c + 1) * tx;
        top * (1.0 - ty) + bottom * ty
    }
}

impl Ground {
    /// Height of the ground under (x, y).
    pub fn height_at(&self, x: f32, y: f32) -> f32 {
        match self {
            Self::Flat => 0.0,
            Self::Tile(tile) => tile.height_at(x, y),
        }
    }

    /// A collider for this ground (material is set by the caller).
    pub fn collider_builder(&self) -> ColliderBuilder {
        match self {
            Self::Flat => ColliderBuilder::new(SharedShape::halfspace(Vector::Z)),
            Self::Tile(tile) => {
                // Parry's heightfield: heights(i, j) with i along local z and j along local x,
                // heights along local y, centred on the origin. Rotating by +90 degrees about x
                // maps local y to world z and local z to world -y, so row i of parry's matrix
                // must hold world row (n - 1 - i).
                let n = tile.n;
                let mut m = Array2::zeros(n, n);
                for i in 0..n {
                    for j in 0..n {
                        m[(i, j)] = tile.heights[(n - 1 - i) * n + j];
                    }
                }
                let scale = Vector::new(tile.size_m, 1.0, tile.size_m);
                ColliderBuilder::heightfield(m, scale).rotation(Vector::new(std::f32::consts::FRAC_PI_2, 0.0, 0.0))
            }
        }
    }
}
