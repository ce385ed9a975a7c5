//! Motor configuration, unit scaling (degrees ⇄ APT counts), the travel [`Limits`] and the
//! motion-time model that move timeouts are derived from.
//!
//! [`MotorConfig`] is parsed once, from the `[motor]` table of the service configuration or
//! the `gonio motor` flags, and [`MotorConfig::limits`] is the one copy of the travel limits:
//! the driver refuses moves with it, the sweep plan's dry-run check and the API's move check
//! use the same value, so they cannot disagree on a default.

use serde::{Deserialize, Serialize};
use std::time::Duration;

/// Sampling interval of the TDC001 servo loop, s: T = 2048 / 6e6 (protocol document, "DC servo
/// controllers" scaling of velocity and acceleration).
pub const SERVO_PERIOD_S: f64 = 2048.0 / 6.0e6;

/// Settings of the rotation stage and its controller. Degrees at this interface; the driver
/// converts to counts with [`Scaling`].
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct MotorConfig {
    /// Encoder counts per degree of stage rotation. 1638.4 for the CR1-Z7 by Thorlabs' stage
    /// configuration (48 encoder counts per motor turn × 256:1 gearbox / 7.5° per motor-side
    /// revolution), but other sources give 12288: check on the bench (see the module doc).
    pub counts_per_degree: f64,
    /// Cruise velocity of moves, deg/s.
    pub velocity_deg_s: f64,
    /// Acceleration (and deceleration) of moves, deg/s².
    pub acceleration_deg_s2: f64,
    /// Homing velocity, deg/s. Never 0: a controller left with home velocity 0 never homes.
    pub home_velocity_deg_s: f64,
    /// Allowed target range (min, max), degrees on the homed position counter.
    pub soft_limits_deg: (f64, f64),
    /// Ranges (a, b) the stage must neither stop in nor pass through (e.g. where the light
    /// source would hit the camera), degrees on the homed position counter.
    pub forbidden_deg: Vec<(f64, f64)>,
    /// Refuse `move_to` until the controller reports the stage homed (soft limits mean nothing
    /// on an unhomed counter).
    pub require_homed: bool,
    /// A move is reported done only if the controller's final position is within this many
    /// degrees of the target.
    pub position_tolerance_deg: f64,
    pub timeouts: Timeouts,
}

impl Default for MotorConfig {
    fn default() -> Self {
        MotorConfig {
            counts_per_degree: 1638.4,
            velocity_deg_s: 10.0,
            acceleration_deg_s2: 10.0,
            home_velocity_deg_s: 5.0,
            soft_limits_deg: (-180.0, 180.0),
            forbidden_deg: Vec::new(),
            require_homed: true,
            position_tolerance_deg: 0.01,
            timeouts: Timeouts::default(),
        }
    }
}

/// Every bound the driver puts on waiting, seconds.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct Timeouts {
    /// Wait for the reply to one request (HW_GET_INFO, GET_VELPARAMS, status…).
    pub reply_s: f64,
    /// Attempts per request before giving up (a lost frame is retried).
    pub attempts: u32,
    /// Writing one frame to the port.
    pub write_s: f64,
    /// Wait for MOVE_HOMED after MOVE_HOME.
    pub home_s: f64,
    /// Move timeout = motion time × factor + margin.
    pub move_factor: f64,
    pub move_margin_s: f64,
    /// Wait for MOVE_STOPPED after MOVE_STOP (plus the deceleration time).
    pub stop_s: f64,
    /// Interval of ACK_DCSTATUSUPDATE keep-alives (the controller needs one at least every
    /// second or it stops sending status after ~50 updates).
    pub keepalive_s: f64,
    /// No status frame for this long while updates should flow: restart them.
    pub status_stale_s: f64,
    /// Reconnect backoff after the port disappears: first wait, doubling up to the max.
    pub reconnect_min_s: f64,
    pub reconnect_max_s: f64,
}

impl Default for Timeouts {
    fn default() -> Self {
        Timeouts {
            reply_s: 0.5,
            attempts: 3,
            write_s: 1.0,
            home_s: 120.0,
            move_factor: 1.5,
            move_margin_s: 3.0,
            stop_s: 3.0,
            keepalive_s: 0.5,
            status_stale_s: 1.5,
            reconnect_min_s: 0.2,
            reconnect_max_s: 5.0,
        }
    }
}

/// Why a configuration cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    #[error("motor config: {field} = {value} must be a finite number > 0")]
    NotPositive { field: &'static str, value: f64 },
    #[error("motor config: soft_limits_deg ({0}, {1}) must be finite with min < max")]
    SoftLimits(f64, f64),
    #[error("motor config: forbidden_deg entry {index} ({a}, {b}) must be finite with a < b")]
    Forbidden { index: usize, a: f64, b: f64 },
    #[error("motor config: {field} = {value} does not fit the controller's 32-bit field")]
    OutOfRange { field: &'static str, value: f64 },
}

pub(crate) fn secs(s: f64) -> Duration {
    Duration::from_secs_f64(s.max(0.0))
}

impl MotorConfig {
    /// Checks every field a user can get wrong; the driver refuses to connect otherwise.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let t = &self.timeouts;
        let positive: [(&'static str, f64); 13] = [
            ("counts_per_degree", self.counts_per_degree),
            ("velocity_deg_s", self.velocity_deg_s),
            ("acceleration_deg_s2", self.acceleration_deg_s2),
            ("home_velocity_deg_s", self.home_velocity_deg_s),
            ("position_tolerance_deg", self.position_tolerance_deg),
            ("timeouts.reply_s", t.reply_s),
            ("timeouts.write_s", t.write_s),
            ("timeouts.home_s", t.home_s),
            ("timeouts.move_factor", t.move_factor),
            ("timeouts.stop_s", t.stop_s),
            ("timeouts.keepalive_s", t.keepalive_s),
            ("timeouts.status_stale_s", t.status_stale_s),
            ("timeouts.reconnect_min_s", t.reconnect_min_s),
        ];
        for (field, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                return Err(ConfigError::NotPositive { field, value });
            }
        }
        if !(t.reconnect_max_s.is_finite() && t.reconnect_max_s >= t.reconnect_min_s) {
            return Err(ConfigError::NotPositive {
                field: "timeouts.reconnect_max_s",
                value: t.reconnect_max_s,
            });
        }
        if !(t.move_margin_s.is_finite() && t.move_margin_s >= 0.0) {
            return Err(ConfigError::NotPositive {
                field: "timeouts.move_margin_s",
                value: t.move_margin_s,
            });
        }
        if t.attempts == 0 {
            return Err(ConfigError::NotPositive {
                field: "timeouts.attempts",
                value: 0.0,
            });
        }
        let (lo, hi) = self.soft_limits_deg;
        if !(lo.is_finite() && hi.is_finite() && lo < hi) {
            return Err(ConfigError::SoftLimits(lo, hi));
        }
        for (index, &(a, b)) in self.forbidden_deg.iter().enumerate() {
            if !(a.is_finite() && b.is_finite() && a < b) {
                return Err(ConfigError::Forbidden { index, a, b });
            }
        }
        let s = self.scaling();
        for (field, v) in [
            (
                "soft_limits_deg",
                lo.abs().max(hi.abs()) * self.counts_per_degree,
            ),
            (
                "velocity_deg_s",
                s.velocity_to_apt(self.velocity_deg_s) as f64,
            ),
            (
                "acceleration_deg_s2",
                s.acceleration_to_apt(self.acceleration_deg_s2) as f64,
            ),
            (
                "home_velocity_deg_s",
                s.velocity_to_apt(self.home_velocity_deg_s) as f64,
            ),
        ] {
            if v >= i32::MAX as f64 {
                return Err(ConfigError::OutOfRange { field, value: v });
            }
        }
        Ok(())
    }

    /// The travel limits and motion parameters of this stage.
    pub fn limits(&self) -> Limits {
        Limits {
            soft_min_deg: self.soft_limits_deg.0,
            soft_max_deg: self.soft_limits_deg.1,
            forbidden_deg: self.forbidden_deg.clone(),
            velocity_deg_s: self.velocity_deg_s,
            acceleration_deg_s2: self.acceleration_deg_s2,
        }
    }

    /// The unit conversion this configuration implies.
    pub fn scaling(&self) -> Scaling {
        Scaling {
            counts_per_degree: self.counts_per_degree,
        }
    }
}

/// Where the stage may go and how fast it gets there, degrees on the homed position counter.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Limits {
    pub soft_min_deg: f64,
    pub soft_max_deg: f64,
    /// Closed ranges the stage must neither stop in nor pass through.
    pub forbidden_deg: Vec<(f64, f64)>,
    pub velocity_deg_s: f64,
    pub acceleration_deg_s2: f64,
}

/// A target or a move the limits refuse.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LimitViolation {
    #[error("{target_deg} is not a finite angle")]
    NotFinite { target_deg: f64 },
    #[error("{target_deg}° is outside the soft limits [{min_deg}, {max_deg}]°")]
    SoftLimit {
        target_deg: f64,
        min_deg: f64,
        max_deg: f64,
    },
    #[error("{target_deg}° is inside the forbidden stage range [{}, {}]°", range_deg.0, range_deg.1)]
    Inside {
        target_deg: f64,
        range_deg: (f64, f64),
    },
    #[error("the move {from_deg}° → {target_deg}° crosses the forbidden stage range [{}, {}]°", range_deg.0, range_deg.1)]
    Crosses {
        from_deg: f64,
        target_deg: f64,
        range_deg: (f64, f64),
    },
}

impl Limits {
    /// Whether a stage may stop at `deg`: finite, inside the soft limits, outside every
    /// forbidden range.
    pub fn check_target(&self, deg: f64) -> Result<(), LimitViolation> {
        if !deg.is_finite() {
            return Err(LimitViolation::NotFinite { target_deg: deg });
        }
        if deg < self.soft_min_deg || deg > self.soft_max_deg {
            return Err(LimitViolation::SoftLimit {
                target_deg: deg,
                min_deg: self.soft_min_deg,
                max_deg: self.soft_max_deg,
            });
        }
        if let Some(&range_deg) = self.inside(deg) {
            return Err(LimitViolation::Inside {
                target_deg: deg,
                range_deg,
            });
        }
        Ok(())
    }

    /// The forbidden range containing `deg`, if any.
    pub fn inside(&self, deg: f64) -> Option<&(f64, f64)> {
        self.forbidden_deg
            .iter()
            .find(|&&(a, b)| deg >= a && deg <= b)
    }

    /// The first forbidden range that the straight path from `from` to `to` touches (closed
    /// ranges: ending on a boundary counts), if any.
    pub fn crossed(&self, from: f64, to: f64) -> Option<(f64, f64)> {
        let (lo, hi) = if from <= to { (from, to) } else { (to, from) };
        self.forbidden_deg
            .iter()
            .copied()
            .find(|&(a, b)| lo <= b && a <= hi)
    }

    /// Like [`Limits::crossed`], but ignoring a range that `from` already lies in (for a plan
    /// check that has reported that position already: leaving is the way out).
    pub fn crossed_leaving(&self, from: f64, to: f64) -> Option<(f64, f64)> {
        let (lo, hi) = if from <= to { (from, to) } else { (to, from) };
        self.forbidden_deg
            .iter()
            .copied()
            .find(|&(a, b)| lo <= b && a <= hi && !(from >= a && from <= b))
    }

    /// Whether the stage may move from `from` to `to`: the target is allowed and the path
    /// touches no forbidden range (APT absolute moves travel the straight way on the counter).
    pub fn check_move(&self, from: f64, to: f64) -> Result<(), LimitViolation> {
        self.check_target(to)?;
        match self.crossed(from, to) {
            Some(range_deg) => Err(LimitViolation::Crosses {
                from_deg: from,
                target_deg: to,
                range_deg,
            }),
            None => Ok(()),
        }
    }

    /// Seconds for a point-to-point move of `d` degrees (trapezoidal velocity profile).
    pub fn move_time_s(&self, d: f64) -> f64 {
        trapezoid_time_s(
            d,
            self.velocity_deg_s.max(1e-9),
            self.acceleration_deg_s2.max(1e-9),
        )
    }
}

/// Degrees ⇄ APT units for one stage.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scaling {
    pub counts_per_degree: f64,
}

impl Scaling {
    /// Position counts for an angle: counts = counts_per_degree × deg, rounded to the nearest.
    pub fn deg_to_counts(&self, deg: f64) -> i32 {
        let c = (deg * self.counts_per_degree).round();
        c.clamp(i32::MIN as f64, i32::MAX as f64) as i32
    }

    pub fn counts_to_deg(&self, counts: i32) -> f64 {
        f64::from(counts) / self.counts_per_degree
    }

    /// APT velocity = counts/s × T × 65536.
    pub fn velocity_to_apt(&self, deg_s: f64) -> i32 {
        let v = (deg_s * self.counts_per_degree * SERVO_PERIOD_S * 65536.0).round();
        v.clamp(0.0, i32::MAX as f64) as i32
    }

    /// Inverse of [`Scaling::velocity_to_apt`], deg/s.
    pub fn apt_to_velocity(&self, apt: i32) -> f64 {
        f64::from(apt) / (self.counts_per_degree * SERVO_PERIOD_S * 65536.0)
    }

    /// APT acceleration = counts/s² × T² × 65536.
    pub fn acceleration_to_apt(&self, deg_s2: f64) -> i32 {
        let a =
            (deg_s2 * self.counts_per_degree * SERVO_PERIOD_S * SERVO_PERIOD_S * 65536.0).round();
        a.clamp(0.0, i32::MAX as f64) as i32
    }

    /// Inverse of [`Scaling::acceleration_to_apt`], deg/s².
    pub fn apt_to_acceleration(&self, apt: i32) -> f64 {
        f64::from(apt) / (self.counts_per_degree * SERVO_PERIOD_S * SERVO_PERIOD_S * 65536.0)
    }
}

/// Duration of a trapezoidal move over `distance` (any unit) with cruise velocity `v` and
/// acceleration `a` (same unit per s, per s²): triangular when the distance is too short to
/// reach `v` (2·√(d/a)), otherwise d/v + v/a.
pub fn trapezoid_time_s(distance: f64, v: f64, a: f64) -> f64 {
    let d = distance.abs();
    if d == 0.0 {
        return 0.0;
    }
    if d < v * v / a {
        2.0 * (d / a).sqrt()
    } else {
        d / v + v / a
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_validates_and_scales_as_the_protocol_says() {
        let cfg = MotorConfig::default();
        cfg.validate().unwrap();
        let s = cfg.scaling();
        assert_eq!(s.deg_to_counts(1.0), 1638);
        assert_eq!(s.deg_to_counts(10.0), 16384);
        assert_eq!(s.deg_to_counts(-90.0), -147456);
        // 1638.4 counts/deg × (2048/6e6 s) × 65536 = 36650.387… per deg/s.
        assert_eq!(s.velocity_to_apt(1.0), 36650);
        // × T again: 12.5100… per deg/s².
        assert_eq!(s.acceleration_to_apt(100.0), 1251);
        assert!((s.apt_to_velocity(s.velocity_to_apt(5.0)) - 5.0).abs() < 1e-4);
    }

    #[test]
    fn trapezoid_time_matches_hand_values() {
        // v = 5, a = 5: ramp takes 1 s over 2.5 units each way; 10 units → 10/5 + 1 = 3 s.
        assert!((trapezoid_time_s(10.0, 5.0, 5.0) - 3.0).abs() < 1e-12);
        // 1.25 units is triangular: 2·√(1.25/5) = 1 s.
        assert!((trapezoid_time_s(-1.25, 5.0, 5.0) - 1.0).abs() < 1e-12);
        assert_eq!(trapezoid_time_s(0.0, 5.0, 5.0), 0.0);
    }

    #[test]
    fn bad_fields_are_named() {
        let cfg = MotorConfig {
            home_velocity_deg_s: 0.0,
            ..MotorConfig::default()
        };
        let e = cfg.validate().unwrap_err().to_string();
        assert!(e.contains("home_velocity_deg_s"), "{e}");
        let cfg = MotorConfig {
            forbidden_deg: vec![(10.0, 5.0)],
            ..MotorConfig::default()
        };
        assert!(
            cfg.validate()
                .unwrap_err()
                .to_string()
                .contains("forbidden_deg entry 0")
        );
        let cfg = MotorConfig {
            soft_limits_deg: (5.0, 5.0),
            ..MotorConfig::default()
        };
        assert!(matches!(cfg.validate(), Err(ConfigError::SoftLimits(..))));
    }

    #[test]
    fn limits_refuse_targets_outside_and_paths_through_forbidden_ranges() {
        let l = MotorConfig {
            soft_limits_deg: (-50.0, 95.0),
            forbidden_deg: vec![(80.0, 90.0)],
            ..MotorConfig::default()
        }
        .limits();
        assert_eq!(l.check_target(0.0), Ok(()));
        assert!(matches!(
            l.check_target(-60.0),
            Err(LimitViolation::SoftLimit { .. })
        ));
        assert!(matches!(
            l.check_target(f64::NAN),
            Err(LimitViolation::NotFinite { .. })
        ));
        assert!(matches!(
            l.check_target(80.0),
            Err(LimitViolation::Inside { .. })
        ));
        assert_eq!(l.check_move(0.0, 79.9), Ok(()));
        assert_eq!(
            l.check_move(0.0, 95.0),
            Err(LimitViolation::Crosses {
                from_deg: 0.0,
                target_deg: 95.0,
                range_deg: (80.0, 90.0)
            })
        );
        assert!(l.check_move(95.0, 0.0).is_err(), "either direction");
        assert_eq!(l.check_move(90.1, 95.0), Ok(()));
        // 10 °/s, 10 °/s²: 40° is a trapezoid of 4 s cruise + 1 s ramps.
        let d = MotorConfig::default().limits();
        assert!((d.move_time_s(40.0) - 5.0).abs() < 1e-12);
    }

    #[test]
    fn deserializes_from_toml_with_defaults() {
        let cfg: MotorConfig = toml::from_str(
            "counts_per_degree = 12288.0\nforbidden_deg = [[80.0, 100.0]]\n[timeouts]\nhome_s = 60.0\n",
        )
        .unwrap();
        assert_eq!(cfg.counts_per_degree, 12288.0);
        assert_eq!(cfg.forbidden_deg, vec![(80.0, 100.0)]);
        assert_eq!(cfg.timeouts.home_s, 60.0);
        assert_eq!(cfg.timeouts.reply_s, Timeouts::default().reply_s);
    }
}
