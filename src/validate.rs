//! Checks for numbers that come from clients. Every service runs these before acting, so that a
//! NaN or a sloppy quaternion is answered with a message that says what to fix instead of
//! reaching the physics or a model.

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use thiserror::Error;

use crate::robot::Workspace;
use crate::se3::Pose;

/// How far from 1 a quaternion's norm may be before it is rejected rather than normalised.
pub const QUATERNION_NORM_TOLERANCE: f64 = 1e-3;

#[derive(Debug, Clone, PartialEq, Error)]
pub enum ValidationError {
    #[error("{field} is missing")]
    Missing { field: String },
    #[error("{field} must be finite, got {value}")]
    NotFinite { field: String, value: f64 },
    #[error(
        "{field} must be a unit quaternion (w, x, y, z), but its norm is {norm:.6}; normalise it (|norm - 1| <= {QUATERNION_NORM_TOLERANCE})"
    )]
    NotUnitQuaternion { field: String, norm: f64 },
    #[error(
        "{field} ({x:.4}, {y:.4}, {z:.4}) m is outside the workspace [{min:?}, {max:?}] m; choose a position inside it"
    )]
    OutsideWorkspace {
        field: String,
        x: f64,
        y: f64,
        z: f64,
        min: [f64; 3],
        max: [f64; 3],
    },
    #[error("{field} = {value} is out of range: {expected}")]
    OutOfRange {
        field: String,
        value: f64,
        expected: String,
    },
    #[error("{0}")]
    Other(String),
}

/// A finite number, or an error naming the field.
pub fn finite(field: &str, value: f64) -> Result<f64, ValidationError> {
    if value.is_finite() {
        Ok(value)
    } else {
        Err(ValidationError::NotFinite {
            field: field.to_string(),
            value,
        })
    }
}

/// A finite 3-vector.
pub fn vector3(field: &str, v: [f64; 3]) -> Result<Vector3<f64>, ValidationError> {
    for (axis, x) in ["x", "y", "z"].iter().zip(v) {
        finite(&format!("{field}.{axis}"), x)?;
    }
    Ok(Vector3::from(v))
}

/// A unit quaternion given as (w, x, y, z). Within the tolerance it is renormalised exactly.
pub fn unit_quaternion(
    field: &str,
    wxyz: [f64; 4],
) -> Result<UnitQuaternion<f64>, ValidationError> {
    for (c, x) in ["w", "x", "y", "z"].iter().zip(wxyz) {
        finite(&format!("{field}.{c}"), x)?;
    }
    let q = Quaternion::new(wxyz[0], wxyz[1], wxyz[2], wxyz[3]);
    let norm = q.norm();
    if (norm - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
        return Err(ValidationError::NotUnitQuaternion {
            field: field.to_string(),
            norm,
        });
    }
    Ok(UnitQuaternion::from_quaternion(q))
}

/// A pose from a position and a (w, x, y, z) quaternion.
pub fn pose(field: &str, xyz: [f64; 3], wxyz: [f64; 4]) -> Result<Pose, ValidationError> {
    let t = vector3(&format!("{field}.position"), xyz)?;
    let r = unit_quaternion(&format!("{field}.orientation"), wxyz)?;
    Ok(Isometry3::from_parts(Translation3::from(t), r))
}

/// The pose's position lies in the workspace.
pub fn in_workspace(field: &str, pose: &Pose, ws: &Workspace) -> Result<(), ValidationError> {
    let p = pose.translation.vector;
    if ws.contains(&p) {
        Ok(())
    } else {
        Err(ValidationError::OutsideWorkspace {
            field: field.to_string(),
            x: p.x,
            y: p.y,
            z: p.z,
            min: ws.min.into(),
            max: ws.max.into(),
        })
    }
}

/// A number in a closed range.
pub fn in_range(field: &str, value: f64, lo: f64, hi: f64) -> Result<f64, ValidationError> {
    finite(field, value)?;
    if value < lo || value > hi {
        return Err(ValidationError::OutOfRange {
            field: field.to_string(),
            value,
            expected: format!("expected a value in [{lo}, {hi}]"),
        });
    }
    Ok(value)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejects_nan_and_names_the_field() {
        let e = pose("target", [f64::NAN, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]).unwrap_err();
        assert!(e.to_string().contains("target.position.x"), "{e}");
        let e = pose("target", [0.0; 3], [1.0, f64::INFINITY, 0.0, 0.0]).unwrap_err();
        assert!(e.to_string().contains("target.orientation.x"), "{e}");
    }

    #[test]
    fn rejects_non_unit_quaternion_with_its_norm() {
        let e = unit_quaternion("q", [1.0, 1.0, 0.0, 0.0]).unwrap_err();
        assert!(e.to_string().contains("1.414214"), "{e}");
        let e = unit_quaternion("q", [0.0, 0.0, 0.0, 0.0]).unwrap_err();
        assert!(e.to_string().contains("0.000000"), "{e}");
    }

    #[test]
    fn accepts_nearly_unit_quaternions() {
        let q = unit_quaternion("q", [1.0005, 0.0, 0.0, 0.0]).unwrap();
        assert!((q.quaternion().norm() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn workspace_check() {
        let ws = Workspace {
            min: Vector3::new(0.2, -0.3, 0.0),
            max: Vector3::new(0.8, 0.3, 0.5),
        };
        let inside = pose("p", [0.5, 0.0, 0.2], [1.0, 0.0, 0.0, 0.0]).unwrap();
        assert!(in_workspace("p", &inside, &ws).is_ok());
        let outside = pose("p", [0.5, 0.0, 0.9], [1.0, 0.0, 0.0, 0.0]).unwrap();
        let e = in_workspace("p", &outside, &ws).unwrap_err();
        assert!(e.to_string().contains("outside the workspace"), "{e}");
    }

    #[test]
    fn range_check() {
        assert!(in_range("rate_hz", 10.0, 0.0, 60.0).is_ok());
        assert!(in_range("rate_hz", 100.0, 0.0, 60.0).is_err());
        assert!(in_range("rate_hz", f64::NAN, 0.0, 60.0).is_err());
    }
}
