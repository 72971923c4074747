//! Robot motion models owned by the physics side (the coordinator or the reference
//! engine). Agents never move themselves; they only send commands.

use crate::geom::{Arena, Vec2};

/// Single integrator: `p += dt u`, then clipped to the arena (SPEC 2).
pub fn single_integrator(p: Vec2, u: Vec2, dt: f64, arena: &Arena) -> Vec2 {
    arena.clamp(p + dt * u)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn moves_and_stays_inside() {
        let a = Arena::ROBOTARIUM;
        assert_eq!(
            single_integrator(Vec2::zeros(), Vec2::new(0.1, 0.0), 0.5, &a),
            Vec2::new(0.05, 0.0)
        );
        assert_eq!(
            single_integrator(Vec2::new(1.59, 0.0), Vec2::new(1.0, 0.0), 0.5, &a),
            Vec2::new(1.6, 0.0)
        );
    }
}
