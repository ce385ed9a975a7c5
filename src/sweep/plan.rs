//! A sweep plan is data (thesis §5.2): the camera fixed at θv, the light stepped through θl
//! with fine steps near specular (θl = −θv) and coarse steps elsewhere, blocked ranges where
//! the source arm shadows the camera left out, for each sample azimuth and repeat.
//!
//! Flow: [`SweepPlan::with`] (the configured defaults with a request's typed [`PlanOverrides`])
//! → [`SweepPlan::validate`] (numbers that make no sense) → [`SweepPlan::expand`] (the ordered
//! [`Step`]s) → [`check_limits`] (the stage's [`Limits`]: soft limits and forbidden ranges,
//! including the path between steps) and [`estimate_duration`]. Nothing here touches a device,
//! which is what makes dry runs free. Angles in degrees, times in seconds.
//!
//! A range may be given either way round: `theta_l_from_deg`/`theta_l_to_deg` and each blocked
//! `[a, b]` mean the angles between the two ends.
//!
//! The stage angle equals θl: stage zero puts the source on the sample normal.

use crate::instrument::camera::bracket::BracketPolicy;
use crate::instrument::motor::LimitViolation;
pub use crate::instrument::motor::Limits;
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
    /// Changes to the camera's exposure bracket policy for this sweep; `None` uses it as
    /// configured.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bracket: Option<BracketOverrides>,
}

/// Fields of the camera's [`BracketPolicy`] a plan may change; `None` keeps the configured one.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BracketOverrides {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub initial: Option<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shutter_min_s: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shutter_max_s: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target_peak_fraction: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub headroom: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub noise_floor_dn: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub step_ratio: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_frames: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub snap_to_nikon: Option<bool>,
}

impl BracketOverrides {
    /// `base` with these fields replaced, validated (the message names the field).
    pub fn apply(&self, base: &BracketPolicy) -> Result<BracketPolicy, String> {
        let mut p = base.clone();
        if let Some(v) = &self.initial {
            p.initial = v.clone();
        }
        macro_rules! set {
            ($($f:ident),*) => { $( if let Some(v) = self.$f { p.$f = v; } )* };
        }
        set!(
            shutter_min_s,
            shutter_max_s,
            target_peak_fraction,
            headroom,
            noise_floor_dn,
            step_ratio,
            max_frames,
            snap_to_nikon
        );
        p.validate()?;
        Ok(p)
    }
}

/// The plan fields a sweep request may change; `None` keeps the configured default.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PlanOverrides {
    pub theta_v_deg: Option<f64>,
    pub theta_l_from_deg: Option<f64>,
    pub theta_l_to_deg: Option<f64>,
    pub fine_step_deg: Option<f64>,
    pub coarse_step_deg: Option<f64>,
    pub fine_half_width_deg: Option<f64>,
    pub blocked_deg: Option<Vec<(f64, f64)>>,
    pub azimuths_deg: Option<Vec<f64>>,
    pub repeats: Option<u32>,
    pub settle_s: Option<f64>,
    pub pause_between_azimuths: Option<bool>,
    pub theta_l_deg: Option<Vec<f64>>,
    pub bracket: Option<BracketOverrides>,
}

/// One measurement: move to `theta_l_deg`, settle, capture the bracket, HDR, store, checkpoint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Step {
    pub index: usize,
    pub azimuth_deg: f64,
    pub repeat: u32,
    pub theta_l_deg: f64,
}

/// Something the plan asks for that the stage must not do.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Violation {
    pub step_index: Option<usize>,
    pub theta_l_deg: f64,
    pub message: String,
}

impl SweepPlan {
    /// This plan (the configured defaults) with the request's overrides, validated.
    pub fn with(&self, o: &PlanOverrides) -> Result<SweepPlan, PlanError> {
        let mut p = self.clone();
        macro_rules! set {
            ($($f:ident),*) => { $( if let Some(v) = &o.$f { p.$f = v.clone(); } )* };
        }
        set!(
            theta_v_deg,
            theta_l_from_deg,
            theta_l_to_deg,
            fine_step_deg,
            coarse_step_deg,
            fine_half_width_deg,
            blocked_deg,
            azimuths_deg,
            repeats,
            settle_s,
            pause_between_azimuths
        );
        if o.theta_l_deg.is_some() {
            p.theta_l_deg = o.theta_l_deg.clone();
        }
        if o.bracket.is_some() {
            p.bracket = o.bracket.clone();
        }
        p.validate()?;
        Ok(p)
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
        for (name, v) in [
            ("theta_l_from_deg", self.theta_l_from_deg),
            ("theta_l_to_deg", self.theta_l_to_deg),
        ] {
            if !(-90.0..=90.0).contains(&v) {
                return field(name, format!("{v} is not an angle in [-90, 90]"));
            }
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
            .find(|(lo, hi)| !(lo.is_finite() && hi.is_finite()))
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
        self.blocked_deg.iter().any(|&(a, b)| {
            let (lo, hi) = (a.min(b), a.max(b));
            t >= lo - 1e-9 && t <= hi + 1e-9
        })
    }

    /// θl values of one pass, ascending, blocked ones left out. Fine points sit on a grid
    /// through specular, so the specular angle itself is always measured (unless blocked).
    pub fn angles(&self) -> Vec<f64> {
        let (from, to) = (
            self.theta_l_from_deg.min(self.theta_l_to_deg),
            self.theta_l_from_deg.max(self.theta_l_to_deg),
        );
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
/// Uses the stage's own [`Limits`]; a move out of a range that a previous step was already
/// reported inside is not reported again.
pub fn check_limits(steps: &[Step], limits: &Limits, start_deg: f64) -> Vec<Violation> {
    let mut out = Vec::new();
    let mut prev = start_deg;
    for s in steps {
        let t = s.theta_l_deg;
        let v = match limits.check_target(t) {
            Err(v) => Some(v),
            Ok(()) => limits
                .crossed_leaving(prev, t)
                .map(|range_deg| LimitViolation::Crosses {
                    from_deg: prev,
                    target_deg: t,
                    range_deg,
                }),
        };
        if let Some(v) = v {
            out.push(Violation {
                step_index: Some(s.index),
                theta_l_deg: t,
                message: format!("θl {v}"),
            });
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

    /// The thesis set-up of `config/default.toml`'s `[sweep]` (the config module checks that
    /// its table parses to a plan; this module does not depend on it).
    fn plan() -> SweepPlan {
        SweepPlan {
            theta_v_deg: 24.6,
            theta_l_from_deg: -90.0,
            theta_l_to_deg: 90.0,
            fine_step_deg: 0.5,
            coarse_step_deg: 2.0,
            fine_half_width_deg: 10.0,
            blocked_deg: vec![(18.0, 31.0)],
            azimuths_deg: vec![0.0],
            repeats: 1,
            settle_s: 0.5,
            pause_between_azimuths: true,
            theta_l_deg: None,
            bracket: None,
        }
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
    fn overrides_merge_and_bad_fields_are_named() {
        let d = plan();
        let p = d
            .with(&PlanOverrides {
                theta_l_from_deg: Some(-10.0),
                theta_l_to_deg: Some(-40.0),
                ..Default::default()
            })
            .unwrap();
        assert_eq!(p.theta_l_from_deg, -10.0);
        assert_eq!(p.fine_step_deg, 0.5);
        let reversed = p.angles();
        let forward = d
            .with(&PlanOverrides {
                theta_l_from_deg: Some(-40.0),
                theta_l_to_deg: Some(-10.0),
                ..Default::default()
            })
            .unwrap()
            .angles();
        assert_eq!(reversed, forward, "a range means the same either way round");
        let bad = |o: PlanOverrides| d.with(&o).unwrap_err().to_string();
        let e = bad(PlanOverrides {
            fine_step_deg: Some(0.0),
            ..Default::default()
        });
        assert!(e.contains("fine_step_deg"), "{e}");
        let e = bad(PlanOverrides {
            fine_step_deg: Some(1e-6),
            ..Default::default()
        });
        assert!(e.contains("limit"), "{e}");
        let e = bad(PlanOverrides {
            theta_l_deg: Some(vec![20.0, 25.0]),
            ..Default::default()
        });
        assert!(e.contains("no steps"), "blocked list: {e}");
        let e = bad(PlanOverrides {
            theta_l_to_deg: Some(95.0),
            ..Default::default()
        });
        assert!(e.contains("theta_l_to_deg"), "{e}");
    }

    #[test]
    fn bracket_overrides_change_only_their_fields() {
        let base = BracketPolicy::default();
        let o = BracketOverrides {
            headroom: Some(4.0),
            max_frames: Some(3),
            ..Default::default()
        };
        let p = o.apply(&base).unwrap();
        assert_eq!((p.headroom, p.max_frames), (4.0, 3));
        assert_eq!(p.initial, base.initial);
        let e = BracketOverrides {
            headroom: Some(0.5),
            ..Default::default()
        }
        .apply(&base)
        .unwrap_err();
        assert!(e.contains("headroom"), "{e}");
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
        assert_eq!(l.move_time_s(0.0), 0.0);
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
