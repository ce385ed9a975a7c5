//! A sweep plan is data (thesis §5.2): the camera fixed at θv, the light stepped through θl
//! with fine steps near specular (θl = −θv) and coarse steps elsewhere, blocked ranges where
//! the source arm shadows the camera left out, for each sample azimuth and repeat.
//!
//! Flow: [`SweepPlan::from_json`] (defaults merged with the request, unknown keys refused) →
//! [`SweepPlan::validate`] (numbers that make no sense) → [`SweepPlan::expand`] (the ordered
//! [`Step`]s) → [`check_limits`] (soft limits and forbidden stage ranges, including the path
//! between steps) and [`estimate_duration`]. Nothing here touches a device, which is what makes
//! dry runs free. Angles in degrees, times in seconds.
//!
//! The stage angle equals θl: stage zero puts the source on the sample normal.

use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Upper bound on steps per sweep: a typo in a step size should not queue a week of work.
pub const MAX_STEPS: usize = 20_000;

#[derive(Debug, Error, PartialEq)]
pub enum PlanError {
    #[error("plan: {0}")]
    Shape(String),
    #[error("plan field {field}: {message}")]
    Field {
        field: &'static str,
        message: String,
    },
}

/// Everything the executor needs to run a sweep; stored with the sweep as JSON.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepPlan {
    pub theta_v_deg: f64,
    pub theta_l_from_deg: f64,
    pub theta_l_to_deg: f64,
    pub fine_step_deg: f64,
    pub coarse_step_deg: f64,
    pub fine_half_width_deg: f64,
    /// Inclusive θl ranges that are skipped.
    pub blocked_deg: Vec<(f64, f64)>,
    pub azimuths_deg: Vec<f64>,
    pub repeats: u32,
    pub settle_s: f64,
    pub pause_between_azimuths: bool,
    /// Explicit θl list instead of the fine/coarse grid (blocked ranges still apply).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub theta_l_deg: Option<Vec<f64>>,
    /// Exposure bracket policy of the camera, as its own JSON; `None` uses the camera default.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bracket: Option<serde_json::Value>,
}

/// One measurement: move to `theta_l_deg`, settle, capture the bracket, HDR, store, checkpoint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Step {
    pub index: usize,
    pub azimuth_deg: f64,
    pub repeat: u32,
    pub theta_l_deg: f64,
}

/// Travel limits of the stage, from the motor configuration.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Limits {
    pub soft_min_deg: f64,
    pub soft_max_deg: f64,
    pub forbidden_deg: Vec<(f64, f64)>,
    pub velocity_deg_s: f64,
    pub acceleration_deg_s2: f64,
}

impl Limits {
    /// Reads the keys the motor driver documents in `[motor]`, with the driver defaults.
    pub fn from_motor_table(t: &toml::Table) -> Result<Limits, PlanError> {
        let num = |key: &'static str, default: f64| -> Result<f64, PlanError> {
            match t.get(key) {
                None => Ok(default),
                Some(v) => v
                    .as_float()
                    .or_else(|| v.as_integer().map(|i| i as f64))
                    .ok_or_else(|| PlanError::Field {
                        field: key,
                        message: format!("motor.{key} must be a number, got {v}"),
                    }),
            }
        };
        let pair = |v: &toml::Value| -> Option<(f64, f64)> {
            let a = v.as_array()?;
            let f = |x: &toml::Value| x.as_float().or_else(|| x.as_integer().map(|i| i as f64));
            match a.as_slice() {
                [lo, hi] => Some((f(lo)?, f(hi)?)),
                _ => None,
            }
        };
        let (soft_min_deg, soft_max_deg) = match t.get("soft_limits_deg") {
            None => (-180.0, 180.0),
            Some(v) => pair(v).ok_or_else(|| PlanError::Field {
                field: "soft_limits_deg",
                message: "motor.soft_limits_deg must be [min, max]".into(),
            })?,
        };
        let forbidden_deg = match t.get("forbidden_deg") {
            None => Vec::new(),
            Some(toml::Value::Array(a)) => a
                .iter()
                .map(|v| {
                    pair(v).ok_or_else(|| PlanError::Field {
                        field: "forbidden_deg",
                        message: "motor.forbidden_deg must be a list of [from, to]".into(),
                    })
                })
                .collect::<Result<_, _>>()?,
            Some(_) => {
                return Err(PlanError::Field {
                    field: "forbidden_deg",
                    message: "must be a list of [from, to]".into(),
                });
            }
        };
        Ok(Limits {
            soft_min_deg,
            soft_max_deg,
            forbidden_deg,
            velocity_deg_s: num("velocity_deg_s", 10.0)?,
            acceleration_deg_s2: num("acceleration_deg_s2", 10.0)?,
        })
    }

    /// Time for a point-to-point move of `d` degrees with a trapezoidal velocity profile.
    pub fn move_time_s(&self, d: f64) -> f64 {
        let (v, a, d) = (
            self.velocity_deg_s.max(1e-9),
            self.acceleration_deg_s2.max(1e-9),
            d.abs(),
        );
        if d * a < v * v {
            2.0 * (d / a).sqrt() // triangle: never reaches cruise speed
        } else {
            d / v + v / a
        }
    }
}

/// Something the plan asks for that the stage must not do.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Violation {
    pub step_index: Option<usize>,
    pub theta_l_deg: f64,
    pub message: String,
}

impl SweepPlan {
    /// The defaults with the keys of `overrides` (a JSON object) replaced; unknown keys and
    /// wrong types are errors naming the key.
    pub fn from_json(
        defaults: &SweepPlan,
        overrides: &serde_json::Value,
    ) -> Result<SweepPlan, PlanError> {
        let mut base = serde_json::to_value(defaults).expect("plan serialises");
        let (Some(b), Some(o)) = (base.as_object_mut(), overrides.as_object()) else {
            return Err(PlanError::Shape("the plan must be a JSON object".into()));
        };
        for (k, v) in o {
            b.insert(k.clone(), v.clone());
        }
        let plan: SweepPlan =
            serde_json::from_value(base).map_err(|e| PlanError::Shape(e.to_string()))?;
        plan.validate()?;
        Ok(plan)
    }

    /// Rejects numbers that cannot describe a sweep.
    pub fn validate(&self) -> Result<(), PlanError> {
        let field = |field: &'static str, message: String| Err(PlanError::Field { field, message });
        let all = [
            ("theta_v_deg", self.theta_v_deg),
            ("theta_l_from_deg", self.theta_l_from_deg),
            ("theta_l_to_deg", self.theta_l_to_deg),
            ("fine_step_deg", self.fine_step_deg),
            ("coarse_step_deg", self.coarse_step_deg),
            ("fine_half_width_deg", self.fine_half_width_deg),
            ("settle_s", self.settle_s),
        ];
        if let Some((name, v)) = all.iter().find(|(_, v)| !v.is_finite()) {
            return field(name, format!("{v} is not a finite number"));
        }
        if !(0.0..90.0).contains(&self.theta_v_deg.abs()) {
            return field(
                "theta_v_deg",
                format!("{} is not a view angle in (-90, 90)", self.theta_v_deg),
            );
        }
        if self.theta_l_from_deg > self.theta_l_to_deg {
            return field(
                "theta_l_from_deg",
                format!(
                    "from {} is above to {}",
                    self.theta_l_from_deg, self.theta_l_to_deg
                ),
            );
        }
        if self.theta_l_from_deg < -90.0 || self.theta_l_to_deg > 90.0 {
            return field("theta_l_to_deg", "θl must lie within [-90, 90]".into());
        }
        if self.fine_step_deg <= 0.0 || self.coarse_step_deg <= 0.0 {
            return field("fine_step_deg", "step sizes must be positive".into());
        }
        if self.fine_half_width_deg < 0.0 {
            return field("fine_half_width_deg", "must not be negative".into());
        }
        if self.settle_s < 0.0 || self.settle_s > 600.0 {
            return field(
                "settle_s",
                format!("{} s is outside [0, 600]", self.settle_s),
            );
        }
        if self.azimuths_deg.is_empty() {
            return field("azimuths_deg", "give at least one sample azimuth".into());
        }
        if let Some(a) = self.azimuths_deg.iter().find(|a| !a.is_finite()) {
            return field("azimuths_deg", format!("{a} is not finite"));
        }
        if self.repeats == 0 {
            return field("repeats", "must be at least 1".into());
        }
        if let Some((lo, hi)) = self
            .blocked_deg
            .iter()
            .find(|(lo, hi)| !(lo.is_finite() && hi.is_finite() && lo <= hi))
        {
            return field("blocked_deg", format!("[{lo}, {hi}] is not a range"));
        }
        if let Some(list) = &self.theta_l_deg
            && let Some(t) = list
                .iter()
                .find(|t| !(t.is_finite() && (-90.0..=90.0).contains(*t)))
        {
            return field("theta_l_deg", format!("{t} is not an angle in [-90, 90]"));
        }
        let n = self.angles().len() * self.azimuths_deg.len() * self.repeats as usize;
        if n == 0 {
            return Err(PlanError::Shape(
                "the plan has no steps (everything blocked or an empty range)".into(),
            ));
        }
        if n > MAX_STEPS {
            return Err(PlanError::Shape(format!(
                "the plan has {n} steps, more than the limit of {MAX_STEPS}"
            )));
        }
        Ok(())
    }

    /// Specular light angle for the fixed camera: θl = −θv.
    pub fn specular_deg(&self) -> f64 {
        -self.theta_v_deg
    }

    fn blocked(&self, t: f64) -> bool {
        self.blocked_deg
            .iter()
            .any(|&(lo, hi)| t >= lo - 1e-9 && t <= hi + 1e-9)
    }

    /// θl values of one pass, ascending, blocked ones left out. Fine points sit on a grid
    /// through specular, so the specular angle itself is always measured (unless blocked).
    pub fn angles(&self) -> Vec<f64> {
        let (from, to) = (self.theta_l_from_deg, self.theta_l_to_deg);
        let mut out: Vec<f64> = match &self.theta_l_deg {
            Some(list) => list.clone(),
            None => {
                let s = self.specular_deg();
                let (lo, hi) = (s - self.fine_half_width_deg, s + self.fine_half_width_deg);
                let mut v = Vec::new();
                let coarse_n = ((to - from) / self.coarse_step_deg + 1e-9).floor() as i64;
                for k in 0..=coarse_n.min(MAX_STEPS as i64) {
                    let t = from + k as f64 * self.coarse_step_deg;
                    if t <= lo - 1e-9 || t >= hi + 1e-9 {
                        v.push(t);
                    }
                }
                let kmin = ((lo.max(from) - s) / self.fine_step_deg - 1e-9).ceil() as i64;
                let kmax = ((hi.min(to) - s) / self.fine_step_deg + 1e-9).floor() as i64;
                for k in kmin.max(-(MAX_STEPS as i64))..=kmax.min(MAX_STEPS as i64) {
                    v.push(s + k as f64 * self.fine_step_deg);
                }
                v
            }
        };
        // Round away float noise from k·step so stored angles read cleanly (1e-6 degree).
        for t in &mut out {
            *t = (*t * 1e6).round() / 1e6;
        }
        out.retain(|&t| !self.blocked(t));
        out.sort_by(f64::total_cmp);
        out.dedup_by(|a, b| (*a - *b).abs() < 1e-6);
        out
    }

    /// The ordered steps: azimuth, then repeat, then θl ascending. Every pass approaches its
    /// angles from the same side, so stage backlash is the same for every point.
    pub fn expand(&self) -> Vec<Step> {
        let angles = self.angles();
        let mut steps =
            Vec::with_capacity(angles.len() * self.azimuths_deg.len() * self.repeats as usize);
        for &azimuth_deg in &self.azimuths_deg {
            for repeat in 0..self.repeats {
                for &theta_l_deg in &angles {
                    steps.push(Step {
                        index: steps.len(),
                        azimuth_deg,
                        repeat,
                        theta_l_deg,
                    });
                }
            }
        }
        steps
    }
}

/// Steps outside the soft limits or inside a forbidden range, and moves that would cross a
/// forbidden range on the way (starting from `start_deg`, the stage position before the sweep).
pub fn check_limits(steps: &[Step], limits: &Limits, start_deg: f64) -> Vec<Violation> {
    let mut out = Vec::new();
    let mut prev = start_deg;
    for s in steps {
        let t = s.theta_l_deg;
        if t < limits.soft_min_deg || t > limits.soft_max_deg {
            out.push(Violation {
                step_index: Some(s.index),
                theta_l_deg: t,
                message: format!(
                    "θl {t}° is outside the soft limits [{}, {}]°",
                    limits.soft_min_deg, limits.soft_max_deg
                ),
            });
        }
        for &(lo, hi) in &limits.forbidden_deg {
            let (a, b) = (prev.min(t), prev.max(t));
            if t >= lo && t <= hi {
                out.push(Violation {
                    step_index: Some(s.index),
                    theta_l_deg: t,
                    message: format!("θl {t}° is inside the forbidden stage range [{lo}, {hi}]°"),
                });
            } else if a < hi && b > lo && !(prev >= lo && prev <= hi) {
                out.push(Violation {
                    step_index: Some(s.index),
                    theta_l_deg: t,
                    message: format!(
                        "the move {prev}° → {t}° crosses the forbidden stage range [{lo}, {hi}]°"
                    ),
                });
            }
        }
        prev = t;
    }
    out
}

/// Estimated seconds: moves (trapezoidal profile), settling, and per step the capture time
/// `capture_s` (exposures plus camera overhead).
pub fn estimate_duration(
    steps: &[Step],
    limits: &Limits,
    start_deg: f64,
    settle_s: f64,
    capture_s: f64,
) -> f64 {
    let mut prev = start_deg;
    let mut total = 0.0;
    for s in steps {
        total += limits.move_time_s(s.theta_l_deg - prev) + settle_s + capture_s;
        prev = s.theta_l_deg;
    }
    total
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;

    fn plan() -> SweepPlan {
        Config::default().sweep
    }

    fn limits() -> Limits {
        Limits {
            soft_min_deg: -95.0,
            soft_max_deg: 95.0,
            forbidden_deg: vec![],
            velocity_deg_s: 10.0,
            acceleration_deg_s2: 10.0,
        }
    }

    #[test]
    fn default_plan_is_fine_near_specular_coarse_elsewhere_and_skips_the_arm_shadow() {
        let p = plan();
        let a = p.angles();
        let s = -24.6;
        // Fine grid: s + 0.5 k for |0.5 k| <= 10 → 41 points, all inside [-34.6, -14.6].
        let fine: Vec<f64> = a
            .iter()
            .copied()
            .filter(|t| (t - s).abs() <= 10.0 + 1e-9)
            .collect();
        assert_eq!(fine.len(), 41);
        assert!(
            fine.iter().any(|t| (t - s).abs() < 1e-9),
            "specular itself is measured"
        );
        for w in fine.windows(2) {
            assert!((w[1] - w[0] - 0.5).abs() < 1e-9);
        }
        // Coarse grid from -90 by 2: 91 points, minus those inside the fine zone (-34..-16: 10),
        // minus the blocked [18, 31] (18..30: 7).
        let coarse: Vec<f64> = a
            .iter()
            .copied()
            .filter(|t| (t - s).abs() > 10.0 + 1e-9)
            .collect();
        assert_eq!(coarse.len(), 91 - 10 - 7);
        assert!(a.iter().all(|t| !(18.0..=31.0).contains(t)));
        assert_eq!(a.first(), Some(&-90.0));
        assert_eq!(a.last(), Some(&90.0));
        assert!(a.windows(2).all(|w| w[1] > w[0]));
    }

    #[test]
    fn expansion_orders_azimuth_repeat_angle_with_dense_indices() {
        let mut p = plan();
        p.theta_l_deg = Some(vec![-30.0, -25.0, -20.0]);
        p.azimuths_deg = vec![0.0, 90.0];
        p.repeats = 2;
        let steps = p.expand();
        assert_eq!(steps.len(), 12);
        assert!(steps.iter().enumerate().all(|(i, s)| s.index == i));
        assert_eq!(
            (steps[3].azimuth_deg, steps[3].repeat, steps[3].theta_l_deg),
            (0.0, 1, -30.0)
        );
        assert_eq!((steps[6].azimuth_deg, steps[6].repeat), (90.0, 0));
    }

    #[test]
    fn overrides_merge_and_unknown_or_bad_fields_are_named() {
        let d = Config::default().sweep;
        let p = SweepPlan::from_json(
            &d,
            &serde_json::json!({"theta_l_from_deg": -40, "theta_l_to_deg": -10}),
        )
        .unwrap();
        assert_eq!(p.theta_l_from_deg, -40.0);
        assert_eq!(p.fine_step_deg, 0.5);
        let e = SweepPlan::from_json(&d, &serde_json::json!({"theta_l_form_deg": 1})).unwrap_err();
        assert!(e.to_string().contains("theta_l_form_deg"), "{e}");
        let e = SweepPlan::from_json(&d, &serde_json::json!({"fine_step_deg": 0})).unwrap_err();
        assert!(e.to_string().contains("fine_step_deg"), "{e}");
        let e = SweepPlan::from_json(&d, &serde_json::json!({"fine_step_deg": 1e-6})).unwrap_err();
        assert!(e.to_string().contains("limit"), "{e}");
        let e =
            SweepPlan::from_json(&d, &serde_json::json!({"theta_l_deg": [20, 25]})).unwrap_err();
        assert!(e.to_string().contains("no steps"), "blocked list: {e}");
    }

    #[test]
    fn dry_run_limits_catch_soft_limits_forbidden_points_and_crossings() {
        let mut p = plan();
        p.theta_l_deg = Some(vec![-60.0, -10.0, 5.0, 60.0]);
        let mut l = limits();
        l.soft_min_deg = -50.0;
        l.forbidden_deg = vec![(0.0, 10.0), (40.0, 45.0)];
        let v = check_limits(&p.expand(), &l, 0.0 - 20.0);
        let msgs: Vec<(Option<usize>, &str)> = v
            .iter()
            .map(|v| (v.step_index, v.message.as_str()))
            .collect();
        assert_eq!(v.len(), 3, "{msgs:?}");
        assert!(v[0].message.contains("soft limits") && v[0].step_index == Some(0));
        assert!(v[1].message.contains("inside") && v[1].step_index == Some(2));
        assert!(
            v[2].message.contains("crosses")
                && v[2].message.contains("[40, 45]")
                && v[2].step_index == Some(3)
        );
        assert!(check_limits(&p.expand(), &limits(), 0.0).is_empty());
    }

    #[test]
    fn duration_uses_trapezoid_and_triangle_move_profiles() {
        let l = limits(); // v = 10 °/s, a = 10 °/s²: cruise needs d >= v²/a = 10°
        assert!((l.move_time_s(40.0) - (4.0 + 1.0)).abs() < 1e-12);
        assert!((l.move_time_s(2.5) - 2.0 * (0.25f64).sqrt()).abs() < 1e-12);
        let steps = vec![
            Step {
                index: 0,
                azimuth_deg: 0.0,
                repeat: 0,
                theta_l_deg: 40.0,
            },
            Step {
                index: 1,
                azimuth_deg: 0.0,
                repeat: 0,
                theta_l_deg: 42.5,
            },
        ];
        let t = estimate_duration(&steps, &l, 0.0, 0.5, 2.0);
        assert!((t - (5.0 + 1.0 + 2.5 + 2.5)).abs() < 1e-12, "{t}");
    }
}
