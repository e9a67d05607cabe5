//! Forward kinematics of the front linkage, shared by the plant's physics and the gateway's
//! safety supervisor: the `[kinematics]` table of the machine TOML and the map from joint
//! angles `[swing, boom, arm]` to the arm pin, the grapple pin and the grapple's jaw tips.
//!
//! Frames (docs/contracts.md): the **machine frame** has its origin on the swing axis at
//! ground level, x forward along the undercarriage, y to the left, z up. The upper structure
//! yaws by θ0 about z (counter-clockwise seen from above). In the upper structure's vertical
//! plane, the boom chord (foot pin → arm pin) makes θ1 with the horizontal (positive up) and
//! the arm chord (arm pin → grapple pin) makes θ2 with the boom chord (negative folded under).
//!
//! ```
//! use plant::kinematics::KinematicsConfig;
//! let k = KinematicsConfig {
//!     boom_foot_x_m: 0.15,
//!     boom_foot_z_m: 1.9,
//!     boom_length_m: 5.7,
//!     arm_length_m: 2.9,
//!     tool_offset_m: 1.45,
//! };
//! k.validate().unwrap();
//! // Boom level, arm straight down: the grapple pin is 5.85 m ahead, 2.9 m under the foot pin.
//! let pose = k.forward([0.0, 0.0, -std::f64::consts::FRAC_PI_2]);
//! assert!((pose.grapple_pin[0] - 5.85).abs() < 1e-12);
//! assert!((pose.grapple_pin[2] - (1.9 - 2.9)).abs() < 1e-12);
//! assert!((pose.tool_tip[2] - (1.9 - 2.9 - 1.45)).abs() < 1e-12);
//! ```

use serde::Deserialize;

use crate::error::Error;

/// `[kinematics]`: the geometry of the front linkage.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct KinematicsConfig {
    /// Boom foot pin ahead of the swing axis (m).
    pub boom_foot_x_m: f64,
    /// Boom foot pin above the ground (m).
    pub boom_foot_z_m: f64,
    /// Boom chord, foot pin → arm pin (m).
    pub boom_length_m: f64,
    /// Arm chord, arm pin → grapple pin (m).
    pub arm_length_m: f64,
    /// The grapple hangs freely from its pin: pin → closed jaw tips, straight down (m).
    pub tool_offset_m: f64,
}

/// Positions from [`KinematicsConfig::forward`], in the machine frame (m).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// The arm pin (boom tip).
    pub arm_pin: [f64; 3],
    /// The grapple pin (arm tip): the end effector.
    pub grapple_pin: [f64; 3],
    /// The hanging grapple's jaw tips, `tool_offset_m` below the grapple pin.
    pub tool_tip: [f64; 3],
}

impl KinematicsConfig {
    /// Checks the geometry.
    ///
    /// # Errors
    /// [`Error::Config`] naming the `kinematics.*` field and its value.
    pub fn validate(&self) -> Result<(), Error> {
        let r = |name: &str, v: f64, lo: f64, hi: f64| {
            if (lo..=hi).contains(&v) {
                Ok(())
            } else {
                Err(Error::range(&format!("kinematics.{name}"), v, lo, hi))
            }
        };
        r("boom_foot_x_m", self.boom_foot_x_m, -3.0, 3.0)?;
        r("boom_foot_z_m", self.boom_foot_z_m, 0.0, 5.0)?;
        r("boom_length_m", self.boom_length_m, 1.0, 15.0)?;
        r("arm_length_m", self.arm_length_m, 0.5, 10.0)?;
        r("tool_offset_m", self.tool_offset_m, 0.0, 5.0)
    }

    /// Radial distance from the swing axis and height of the arm pin and the grapple pin
    /// in the upper structure's plane: `([ρ_arm, z_arm], [ρ_pin, z_pin])`.
    #[must_use]
    pub fn planar(&self, boom_rad: f64, arm_rad: f64) -> ([f64; 2], [f64; 2]) {
        let (s1, c1) = boom_rad.sin_cos();
        let (s12, c12) = (boom_rad + arm_rad).sin_cos();
        let arm = [
            self.boom_foot_x_m + self.boom_length_m * c1,
            self.boom_foot_z_m + self.boom_length_m * s1,
        ];
        let pin = [
            arm[0] + self.arm_length_m * c12,
            arm[1] + self.arm_length_m * s12,
        ];
        (arm, pin)
    }

    /// Forward kinematics for joint angles `[swing, boom, arm]` (rad).
    #[must_use]
    pub fn forward(&self, q: [f64; 3]) -> Pose {
        let (arm, pin) = self.planar(q[1], q[2]);
        let (s0, c0) = q[0].sin_cos();
        let to3 = |p: [f64; 2]| [p[0] * c0, p[0] * s0, p[1]];
        let grapple_pin = to3(pin);
        Pose {
            arm_pin: to3(arm),
            grapple_pin,
            tool_tip: [
                grapple_pin[0],
                grapple_pin[1],
                grapple_pin[2] - self.tool_offset_m,
            ],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn k() -> KinematicsConfig {
        KinematicsConfig {
            boom_foot_x_m: 0.15,
            boom_foot_z_m: 1.9,
            boom_length_m: 5.7,
            arm_length_m: 2.9,
            tool_offset_m: 1.45,
        }
    }

    #[test]
    fn swing_rotates_about_z_counter_clockwise() {
        let p = k().forward([std::f64::consts::FRAC_PI_2, 0.0, 0.0]);
        // Boom and arm straight out, house turned 90° left: the pin is on +y.
        assert!(p.grapple_pin[0].abs() < 1e-12);
        assert!((p.grapple_pin[1] - (0.15 + 5.7 + 2.9)).abs() < 1e-12);
        assert!((p.grapple_pin[2] - 1.9).abs() < 1e-12);
    }

    #[test]
    fn boom_up_raises_and_arm_fold_brings_the_pin_in() {
        let base = k().forward([0.0, 0.2, -1.5]);
        let up = k().forward([0.0, 0.3, -1.5]);
        assert!(up.arm_pin[2] > base.arm_pin[2]);
        let folded = k().forward([0.0, 0.2, -2.0]);
        assert!(folded.grapple_pin[0] < base.grapple_pin[0]);
    }

    #[test]
    fn validation_names_the_field() {
        let mut c = k();
        c.arm_length_m = f64::NAN;
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("kinematics.arm_length_m"), "{e}");
        assert!(e.contains("NaN"), "{e}");
    }
}
