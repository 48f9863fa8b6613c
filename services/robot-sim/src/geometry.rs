//! The edge between the library's math (nalgebra, f64) and rapier's (glam, f32), and the solid
//! modelling the task fixtures are made of: plates with rectangular holes built from cuboids.

use miles::se3::Pose;
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use rapier3d::math::{Pose as RPose, Rotation, Vector as RVec};

pub fn to_rvec(v: &Vector3<f64>) -> RVec {
    RVec::new(v.x as f32, v.y as f32, v.z as f32)
}

pub fn from_rvec(v: RVec) -> Vector3<f64> {
    Vector3::new(v.x as f64, v.y as f64, v.z as f64)
}

pub fn to_rpose(p: &Pose) -> RPose {
    let q = p.rotation.quaternion();
    RPose::from_parts(
        to_rvec(&p.translation.vector),
        Rotation::from_xyzw(q.i as f32, q.j as f32, q.k as f32, q.w as f32).normalize(),
    )
}

pub fn from_rpose(p: &RPose) -> Pose {
    let r = p.rotation;
    Isometry3::from_parts(
        Translation3::from(from_rvec(p.translation)),
        UnitQuaternion::from_quaternion(Quaternion::new(
            r.w as f64, r.x as f64, r.y as f64, r.z as f64,
        )),
    )
}

/// A rectangle in a plate's local xy plane: centre and half extents.
#[derive(Debug, Clone, Copy)]
pub struct Rect {
    pub cx: f64,
    pub cy: f64,
    pub hx: f64,
    pub hy: f64,
}

impl Rect {
    pub fn new(cx: f64, cy: f64, hx: f64, hy: f64) -> Self {
        Self { cx, cy, hx, hy }
    }
    fn contains(&self, x: f64, y: f64) -> bool {
        (x - self.cx).abs() < self.hx && (y - self.cy).abs() < self.hy
    }
}

/// A cuboid piece: centre and half extents, in the plate's frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cuboid {
    pub center: Vector3<f64>,
    pub half: Vector3<f64>,
}

/// Decomposes a plate of half extents (hx, hy), spanning z in [z0, z0 + thickness], with
/// rectangular through-holes into cuboids: cut the plate on every hole edge, keep the grid
/// cells outside all holes, and merge runs of kept cells along x to keep the collider count low.
pub fn plate_with_holes(hx: f64, hy: f64, z0: f64, thickness: f64, holes: &[Rect]) -> Vec<Cuboid> {
    let mut xs = vec![-hx, hx];
    let mut ys = vec![-hy, hy];
    for h in holes {
        xs.extend([h.cx - h.hx, h.cx + h.hx]);
        ys.extend([h.cy - h.hy, h.cy + h.hy]);
    }
    let clean = |v: &mut Vec<f64>, lim: f64| {
        v.retain(|x| x.abs() <= lim + 1e-12);
        v.sort_by(|a, b| a.partial_cmp(b).unwrap());
        v.dedup_by(|a, b| (*a - *b).abs() < 1e-9);
    };
    clean(&mut xs, hx);
    clean(&mut ys, hy);
    let hz = thickness / 2.0;
    let cz = z0 + hz;
    let mut out = Vec::new();
    for j in 0..ys.len() - 1 {
        let (y0, y1) = (ys[j], ys[j + 1]);
        let my = 0.5 * (y0 + y1);
        let mut run: Option<f64> = None;
        for i in 0..xs.len() - 1 {
            let (x0, x1) = (xs[i], xs[i + 1]);
            let solid = !holes.iter().any(|h| h.contains(0.5 * (x0 + x1), my));
            match (solid, run) {
                (true, None) => run = Some(x0),
                (false, Some(start)) => {
                    out.push(cuboid_between(start, x0, y0, y1, cz, hz));
                    run = None;
                }
                _ => {}
            }
        }
        if let Some(start) = run {
            out.push(cuboid_between(start, *xs.last().unwrap(), y0, y1, cz, hz));
        }
    }
    out
}

fn cuboid_between(x0: f64, x1: f64, y0: f64, y1: f64, cz: f64, hz: f64) -> Cuboid {
    Cuboid {
        center: Vector3::new(0.5 * (x0 + x1), 0.5 * (y0 + y1), cz),
        half: Vector3::new(0.5 * (x1 - x0), 0.5 * (y1 - y0), hz),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use miles::se3::pose_from_xyz_rotvec;

    #[test]
    fn pose_conversion_round_trips() {
        let p = pose_from_xyz_rotvec([0.5, -0.2, 0.1], [0.3, 2.8, -0.4]);
        let back = from_rpose(&to_rpose(&p));
        assert!((back.translation.vector - p.translation.vector).norm() < 1e-6);
        assert!(back.rotation.angle_to(&p.rotation) < 1e-5);
    }

    #[test]
    fn plate_with_one_hole_covers_the_plate_minus_the_hole() {
        let hole = Rect::new(0.0, 0.0, 0.0064, 0.00265);
        let pieces = plate_with_holes(0.02, 0.015, 0.0, 0.01, &[hole]);
        let area: f64 = pieces.iter().map(|c| 4.0 * c.half.x * c.half.y).sum();
        let expected = 4.0 * 0.02 * 0.015 - 4.0 * hole.hx * hole.hy;
        assert!((area - expected).abs() < 1e-12, "{area} vs {expected}");
        // No piece overlaps the hole.
        for c in &pieces {
            let overlap_x = (c.center.x - hole.cx).abs() < c.half.x + hole.hx - 1e-12;
            let overlap_y = (c.center.y - hole.cy).abs() < c.half.y + hole.hy - 1e-12;
            assert!(!(overlap_x && overlap_y), "{c:?} overlaps the hole");
        }
        // Rows merge: 3 rows, the middle one split in two.
        assert_eq!(pieces.len(), 4);
    }

    #[test]
    fn plate_with_three_holes() {
        let holes = [
            Rect::new(0.0, 0.01, 0.0015, 0.003),
            Rect::new(-0.011, -0.006, 0.003, 0.0015),
            Rect::new(0.011, -0.006, 0.003, 0.0015),
        ];
        let pieces = plate_with_holes(0.025, 0.025, 0.0, 0.02, &holes);
        let area: f64 = pieces.iter().map(|c| 4.0 * c.half.x * c.half.y).sum();
        let holes_area: f64 = holes.iter().map(|h| 4.0 * h.hx * h.hy).sum();
        assert!((area - (0.05 * 0.05 - holes_area)).abs() < 1e-12);
    }
}
