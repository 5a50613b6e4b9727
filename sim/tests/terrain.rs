//! The heightfield the simulator collides with is the one `height_at` describes.

use rand::SeedableRng;
use rapier3d::prelude::*;
use sim::config::TerrainConfig;
use sim::terrain::{Ground, HeightTile, TileKind};

fn resting_height(ground: &Ground, x: f32, y: f32) -> f32 {
    let mut world = PhysicsWorld::new();
    world.gravity = Vector::new(0.0, 0.0, -9.81);
    let fixed = world.bodies.insert(RigidBodyBuilder::fixed());
    world
        .colliders
        .insert_with_parent(ground.collider_builder(), fixed, &mut world.bodies);
    let ball = world.bodies.insert(
        RigidBodyBuilder::dynamic()
            .translation(Vector::new(x, y, 2.0))
            .locked_axes(LockedAxes::TRANSLATION_LOCKED_X | LockedAxes::TRANSLATION_LOCKED_Y),
    );
    world
        .colliders
        .insert_with_parent(ColliderBuilder::ball(0.05), ball, &mut world.bodies);
    for _ in 0..400 {
        world.step();
    }
    world.bodies[ball].translation().z - 0.05
}

#[test]
fn a_ball_rests_where_height_at_says_the_ground_is() {
    let cfg = TerrainConfig::default();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    for kind in [TileKind::SlopeUp, TileKind::StairsDown] {
        let tile = HeightTile::generate(kind, 9, &cfg, &mut rng);
        let ground = Ground::Tile(std::sync::Arc::new(tile));
        // Points in the middle of stair treads (edges every 0.3 m from r = 1 m), where the
        // heightfield triangles and the bilinear lookup agree.
        for (x, y) in [(2.65, 0.3), (-0.4, 3.25), (-2.95, -2.2)] {
            let expected = ground.height_at(x, y);
            let got = resting_height(&ground, x, y);
            assert!(
                (got - expected).abs() < 0.03,
                "{kind:?} at ({x}, {y}): {got} vs {expected}"
            );
            assert!(expected.abs() > 0.1, "the sample point is off the flat spawn square");
        }
    }
}
