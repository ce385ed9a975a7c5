//! Compute jobs: predictions. [`run`] loads the stored profile sets, builds the physics request
//! from the stored [`PredictionParams`] and runs `physics::predict` on a blocking thread (never
//! on the async runtime's threads); the result is stored by `lifecycle::finish` in the same
//! transaction that ends the job.

use super::lifecycle::PredictionResult;
use super::predictions::PhysicsOptions;
use crate::physics::{self, PredictRequest, Prediction};
use crate::queue::{Control, ControlRx, JobOutcome};
use crate::store::predictions::{PredictedCurve, PredictedCurves};
use crate::store::{Store, StoreError};
use num_complex::Complex64;
use serde::{Deserialize, Serialize};

/// A prediction's inputs in interface units, as stored with it (degrees, um). The physics
/// options are flattened in, so stored rows read `{"method": "macf", "theta_v_deg": …}`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PredictionParams {
    #[serde(flatten)]
    pub physics: PhysicsOptions,
    pub theta_v_deg: f64,
    pub theta_l_deg: Vec<f64>,
    pub wavelength_um: f64,
    /// n and κ of the complex index n + iκ.
    pub index: [f64; 2],
    /// Where the index came from, when looked up by material name.
    pub material: Option<String>,
    pub azimuths_deg: Vec<f64>,
}

impl PredictionParams {
    pub fn request(&self) -> PredictRequest {
        let mut req = PredictRequest {
            method: self.physics.method,
            theta_v: self.theta_v_deg.to_radians(),
            theta_l: self.theta_l_deg.iter().map(|t| t.to_radians()).collect(),
            wavelength: self.wavelength_um,
            index: Complex64::new(self.index[0], self.index[1]),
            azimuths: self.azimuths_deg.iter().map(|a| a.to_radians()).collect(),
            accuracy: Default::default(),
        };
        self.physics.apply(&mut req);
        req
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
                intensity_std: c.intensity_std.clone(),
            })
            .collect(),
    }
}

/// Computes prediction `id`; `Err((error, transient))` when it cannot.
async fn compute(store: &Store, id: i64) -> Result<PredictionResult, (String, bool)> {
    let internal = |e: StoreError| (e.to_string(), matches!(e, StoreError::Db { .. }));
    let row = store.prediction_get(id).await.map_err(internal)?;
    let params: PredictionParams = serde_json::from_value(row.params.clone())
        .map_err(|e| (format!("stored parameters unreadable: {e}"), false))?;
    let sets = store
        .afm_profile_sets(&row.batch_ids)
        .await
        .map_err(internal)?;
    let labels: Vec<String> = params.azimuths_deg.iter().map(|a| format!("{a}")).collect();
    let req = params.request();
    // CPU-heavy and synchronous: a blocking thread, so the API keeps answering.
    tokio::task::spawn_blocking(move || -> Result<PredictionResult, String> {
        let p = physics::predict(&sets, &req).map_err(|e| e.to_string())?;
        let mut csv = Vec::new();
        let mut csv_components = Vec::new();
        p.write_csv(&mut csv, false, &labels)
            .map_err(|e| e.to_string())?;
        p.write_csv(&mut csv_components, true, &labels)
            .map_err(|e| e.to_string())?;
        let report = serde_json::to_value(&p.report).map_err(|e| e.to_string())?;
        Ok(PredictionResult {
            curves: curves_of(&p),
            report,
            csv: String::from_utf8_lossy(&csv).into_owned(),
            csv_components: String::from_utf8_lossy(&csv_components).into_owned(),
        })
    })
    .await
    .map_err(|e| (format!("prediction worker panicked: {e}"), false))?
    .map_err(|e| (e, false))
}

/// Runs prediction job `id`. A prediction is one uninterruptible computation: a cancel is
/// honoured before it starts and after it ends (the result is then discarded).
pub async fn run(
    store: &Store,
    prediction_id: i64,
    control: &ControlRx,
) -> (JobOutcome, Option<PredictionResult>) {
    let cancelled = |c: &ControlRx| *c.borrow() == Control::Cancel;
    if cancelled(control) {
        return (JobOutcome::Cancelled, None);
    }
    match compute(store, prediction_id).await {
        Ok(_) if cancelled(control) => (JobOutcome::Cancelled, None),
        Ok(r) => (JobOutcome::Succeeded, Some(r)),
        Err((error, transient)) => (JobOutcome::Failed { error, transient }, None),
    }
}
