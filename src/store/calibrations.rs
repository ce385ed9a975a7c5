//! Calibrations: the constant G (camera counts per second per unit predicted flux) fixed for
//! one material and setup from a reference sample's sweep and prediction.

use super::{Result, Store, StoreError, now_ms};
use crate::store::db::{self, Row};
use serde::Serialize;

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Calibration {
    pub id: i64,
    pub material: String,
    pub setup: String,
    pub g: f64,
    pub reference_sweep: i64,
    pub reference_prediction: i64,
    pub nrmse: f64,
    pub peak_ratio_error: f64,
    pub points: i64,
    pub created_at: i64,
}

#[derive(Clone, Debug)]
pub struct NewCalibration {
    pub material: String,
    pub setup: String,
    pub g: f64,
    pub reference_sweep: i64,
    pub reference_prediction: i64,
    pub nrmse: f64,
    pub peak_ratio_error: f64,
    pub points: i64,
}

fn row_to_calibration(r: &Row) -> Calibration {
    Calibration {
        id: r.get("id"),
        material: r.get("material"),
        setup: r.get("setup"),
        g: r.get("g"),
        reference_sweep: r.get("reference_sweep"),
        reference_prediction: r.get("reference_pred"),
        nrmse: r.get("nrmse"),
        peak_ratio_error: r.get("peak_ratio_error"),
        points: r.get("points"),
        created_at: r.get("created_at"),
    }
}

impl Store {
    pub async fn calibration_create(&self, c: NewCalibration) -> Result<Calibration> {
        let r = db::query(
            "INSERT INTO calibrations (material, setup, g, reference_sweep, reference_pred, nrmse,
             peak_ratio_error, points, created_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?) RETURNING *",
        )
        .bind(&c.material)
        .bind(&c.setup)
        .bind(c.g)
        .bind(c.reference_sweep)
        .bind(c.reference_prediction)
        .bind(c.nrmse)
        .bind(c.peak_ratio_error)
        .bind(c.points)
        .bind(now_ms())
        .fetch_one(self.pool())
        .await
        .map_err(StoreError::db("create calibration"))?;
        Ok(row_to_calibration(&r))
    }

    pub async fn calibration_get(&self, id: i64) -> Result<Calibration> {
        db::query("SELECT * FROM calibrations WHERE id = ?")
            .bind(id)
            .fetch_optional(self.pool())
            .await
            .map_err(StoreError::db("get calibration"))?
            .map(|r| row_to_calibration(&r))
            .ok_or(StoreError::NotFound {
                what: "calibration",
                id,
            })
    }

    /// Calibrations newest first: at most `limit` with ids below `before`.
    pub async fn calibration_list(
        &self,
        before: Option<i64>,
        limit: u32,
    ) -> Result<Vec<Calibration>> {
        let rows = db::query(
            "SELECT * FROM calibrations WHERE (?1 IS NULL OR id < ?1) ORDER BY id DESC LIMIT ?2",
        )
        .bind(before)
        .bind(i64::from(limit))
        .fetch_all(self.pool())
        .await
        .map_err(StoreError::db("list calibrations"))?;
        Ok(rows.iter().map(row_to_calibration).collect())
    }

    /// The newest calibration for a material and setup.
    pub async fn calibration_latest(
        &self,
        material: &str,
        setup: &str,
    ) -> Result<Option<Calibration>> {
        let r = db::query(
            "SELECT * FROM calibrations WHERE material = ? AND setup = ? ORDER BY id DESC LIMIT 1",
        )
        .bind(material)
        .bind(setup)
        .fetch_optional(self.pool())
        .await
        .map_err(StoreError::db("find calibration"))?;
        Ok(r.map(|r| row_to_calibration(&r)))
    }
}
