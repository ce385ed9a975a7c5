//! Compute jobs: predictions. The runner loads the stored profile sets, builds the physics
//! request from the stored parameters and runs `physics::predict` on a blocking thread (never
//! on the async runtime's threads), then stores curves, report and CSV renderings.

use super::worker::Runner;
use super::{Control, ControlRx, Job, JobOutcome, JobSpec};
use crate::physics::{self, Interpolation, Method, PredictRequest, Prediction};
use crate::store::predictions::{PredictedCurve, PredictedCurves};
use crate::store::{Store, StoreError};
use num_complex::Complex64;
use serde::{Deserialize, Serialize};

/// A prediction's inputs in interface units, as stored with it (degrees, um).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PredictionParams {
    pub method: Method,
    pub theta_v_deg: f64,
    pub theta_l_deg: Vec<f64>,
    pub wavelength_um: f64,
    /// n and κ of the complex index n + iκ.
    pub index: [f64; 2],
    /// Where the index came from, when looked up by material name.
    pub material: Option<String>,
    pub azimuths_deg: Vec<f64>,
    /// Circumferential MACF interpolation (absent in rows stored before it existed: auto).
    #[serde(default)]
    pub interpolation: Interpolation,
}

impl PredictionParams {
    pub fn request(&self) -> PredictRequest {
        PredictRequest {
            method: self.method,
            theta_v: self.theta_v_deg.to_radians(),
            theta_l: self.theta_l_deg.iter().map(|t| t.to_radians()).collect(),
            wavelength: self.wavelength_um,
            index: Complex64::new(self.index[0], self.index[1]),
            azimuths: self.azimuths_deg.iter().map(|a| a.to_radians()).collect(),
            interpolation: self.interpolation,
        }
    }
}

/// Curves in interface units (degrees), the stored form of a [`Prediction`].
pub fn curves_of(p: &Prediction) -> PredictedCurves {
    PredictedCurves {
        theta_l_deg: p.theta_l.iter().map(|t| t.to_degrees()).collect(),
        curves: p
            .curves
            .iter()
            .map(|c| PredictedCurve {
                azimuth_deg: c.azimuth.to_degrees(),
                intensity: c.intensity.clone(),
                diffuse: c.diffuse.clone(),
                coherent: c.coherent.clone(),
            })
            .collect(),
    }
}

/// Runs `predict` jobs of the compute lane.
pub struct ComputeRunner {
    pub store: Store,
}

impl ComputeRunner {
    async fn predict(&self, prediction_id: i64) -> Result<(), (String, bool)> {
        let internal = |e: StoreError| (e.to_string(), matches!(e, StoreError::Db { .. }));
        let row = self
            .store
            .prediction_get(prediction_id)
            .await
            .map_err(internal)?;
        let params: PredictionParams = serde_json::from_value(row.params.clone())
            .map_err(|e| (format!("stored parameters unreadable: {e}"), false))?;
        let sets = self
            .store
            .afm_profile_sets(&row.batch_ids)
            .await
            .map_err(internal)?;
        let labels: Vec<String> = params.azimuths_deg.iter().map(|a| format!("{a}")).collect();
        let req = params.request();
        // CPU-heavy and synchronous: a blocking thread, so the API keeps answering.
        let computed = tokio::task::spawn_blocking(move || -> Result<_, String> {
            let p = physics::predict(&sets, &req).map_err(|e| e.to_string())?;
            let mut csv = Vec::new();
            let mut csv_components = Vec::new();
            p.write_csv(&mut csv, false, &labels)
                .map_err(|e| e.to_string())?;
            p.write_csv(&mut csv_components, true, &labels)
                .map_err(|e| e.to_string())?;
            let report = serde_json::to_value(&p.report).map_err(|e| e.to_string())?;
            Ok((
                curves_of(&p),
                report,
                String::from_utf8_lossy(&csv).into_owned(),
                String::from_utf8_lossy(&csv_components).into_owned(),
            ))
        })
        .await
        .map_err(|e| (format!("prediction worker panicked: {e}"), false))?;
        match computed {
            Ok((curves, report, csv, csv_c)) => self
                .store
                .prediction_finish(prediction_id, &curves, &report, &csv, &csv_c)
                .await
                .map_err(internal),
            Err(e) => {
                self.store
                    .prediction_fail(prediction_id, &e)
                    .await
                    .map_err(internal)?;
                Err((e, false))
            }
        }
    }
}

impl Runner for ComputeRunner {
    async fn run(&self, job: Job, control: ControlRx) -> JobOutcome {
        let JobSpec::Predict { prediction_id } = job.spec else {
            return JobOutcome::Failed {
                error: format!("{} is not a compute job", job.spec.kind()),
                transient: false,
            };
        };
        // A prediction is one uninterruptible computation: a cancel is honoured before it
        // starts and after it ends (the result is then discarded).
        let cancelled = |c: &ControlRx| *c.borrow() == Control::Cancel;
        let outcome = if cancelled(&control) {
            JobOutcome::Cancelled
        } else {
            match self.predict(prediction_id).await {
                Ok(()) if cancelled(&control) => JobOutcome::Cancelled,
                Ok(()) => JobOutcome::Succeeded,
                Err((error, transient)) => JobOutcome::Failed { error, transient },
            }
        };
        if outcome == JobOutcome::Cancelled
            && let Err(e) = self
                .store
                .prediction_fail(prediction_id, "cancelled by the operator")
                .await
        {
            tracing::error!(prediction = prediction_id, error = %e, "could not record the cancel");
        }
        outcome
    }
}
