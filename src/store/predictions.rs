//! Predictions: the request as submitted, then (once the compute job ran) the curves, the
//! physics report and the CSV renderings; a BRDF prediction's renderer table (`.npy` bytes)
//! in `prediction_tables`.

use super::{Result, Store, StoreError, Tx, from_json, now_ms, to_json};
use crate::store::db::{self, Row};
use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PredictionState {
    Pending,
    Done,
    Failed,
}

impl PredictionState {
    pub fn as_str(self) -> &'static str {
        match self {
            PredictionState::Pending => "pending",
            PredictionState::Done => "done",
            PredictionState::Failed => "failed",
        }
    }
    pub fn parse(s: &str) -> Option<Self> {
        [
            PredictionState::Pending,
            PredictionState::Done,
            PredictionState::Failed,
        ]
        .into_iter()
        .find(|v| v.as_str() == s)
    }
}

/// Predicted curves in interface units: angles in degrees, flux in um² (G = 1).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct PredictedCurves {
    pub theta_l_deg: Vec<f64>,
    pub curves: Vec<PredictedCurve>,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct PredictedCurve {
    pub azimuth_deg: f64,
    pub intensity: Vec<f64>,
    pub diffuse: Vec<f64>,
    pub coherent: Vec<f64>,
    /// Jackknife standard error of `intensity` (absent when not estimated, and in results
    /// stored before it existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub intensity_std: Option<Vec<f64>>,
}

impl PredictedCurves {
    /// Mean over azimuths (the thesis averages the measured azimuths, §5.2).
    pub fn mean_intensity(&self) -> Vec<f64> {
        let n = self.curves.len().max(1) as f64;
        (0..self.theta_l_deg.len())
            .map(|i| self.curves.iter().map(|c| c.intensity[i]).sum::<f64>() / n)
            .collect()
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct PredictionRow {
    pub id: i64,
    pub sample_id: i64,
    pub method: String,
    pub params: serde_json::Value,
    pub batch_ids: Vec<i64>,
    pub state: PredictionState,
    pub result: Option<PredictedCurves>,
    pub report: Option<serde_json::Value>,
    pub error: Option<String>,
    pub created_at: i64,
    pub finished_at: Option<i64>,
}

/// Which CSV rendering to fetch.
#[derive(Clone, Copy, Debug)]
pub enum CsvKind {
    Intensity,
    Components,
}

/// A prediction ends once: only a pending one takes a result or a failure.
fn pending_or_transition(rows: u64, id: i64, to: &'static str) -> Result<()> {
    if rows == 0 {
        return Err(StoreError::Transition {
            what: "prediction",
            id,
            from: "not pending",
            to,
        });
    }
    Ok(())
}

fn row_to_prediction(r: &Row) -> Result<PredictionRow> {
    let state: String = r.get("state");
    Ok(PredictionRow {
        id: r.get("id"),
        sample_id: r.get("sample_id"),
        method: r.get("method"),
        params: from_json("prediction params", r.get::<&str, _>("params"))?,
        batch_ids: from_json("prediction batches", r.get::<&str, _>("batch_ids"))?,
        state: PredictionState::parse(&state)
            .ok_or_else(|| StoreError::Conflict(format!("unknown prediction state {state}")))?,
        result: r
            .get::<Option<&str>, _>("result")
            .map(|t| from_json("prediction result", t))
            .transpose()?,
        report: r
            .get::<Option<&str>, _>("report")
            .map(|t| from_json("prediction report", t))
            .transpose()?,
        error: r.get("error"),
        created_at: r.get("created_at"),
        finished_at: r.get("finished_at"),
    })
}

impl Store {
    /// Inserts a pending prediction inside `tx` (with its job, by the service); returns its id.
    pub async fn prediction_insert(
        &self,
        tx: &mut Tx,
        sample_id: i64,
        method: &str,
        params: &serde_json::Value,
        batch_ids: &[i64],
    ) -> Result<i64> {
        db::query(
            "INSERT INTO predictions (sample_id, method, params, batch_ids, state, created_at)
             VALUES (?, ?, ?, ?, 'pending', ?) RETURNING id",
        )
        .bind(sample_id)
        .bind(method)
        .bind(to_json("prediction params", params)?)
        .bind(to_json("prediction batches", &batch_ids)?)
        .bind(now_ms())
        .scalar(tx.conn())
        .await
        .map_err(StoreError::db("create prediction"))
    }

    pub async fn prediction_get(&self, id: i64) -> Result<PredictionRow> {
        let r = db::query("SELECT * FROM predictions WHERE id = ?")
            .bind(id)
            .fetch_optional(self.pool())
            .await
            .map_err(StoreError::db("get prediction"))?
            .ok_or(StoreError::NotFound {
                what: "prediction",
                id,
            })?;
        row_to_prediction(&r)
    }

    /// Predictions newest first: at most `limit` with ids below `before`.
    pub async fn prediction_list(
        &self,
        sample_id: Option<i64>,
        before: Option<i64>,
        limit: u32,
    ) -> Result<Vec<PredictionRow>> {
        let rows = db::query(
            "SELECT * FROM predictions WHERE (?1 IS NULL OR sample_id = ?1) AND (?2 IS NULL OR id < ?2)
             ORDER BY id DESC LIMIT ?3",
        )
        .bind(sample_id)
        .bind(before)
        .bind(i64::from(limit))
        .fetch_all(self.pool())
        .await
        .map_err(StoreError::db("list predictions"))?;
        rows.iter().map(row_to_prediction).collect()
    }

    /// Stores the result of a pending prediction (inside the transaction that ends its job).
    pub async fn prediction_finish(
        &self,
        tx: &mut Tx,
        id: i64,
        result: &PredictedCurves,
        report: &serde_json::Value,
        csv: &str,
        csv_components: &str,
    ) -> Result<()> {
        let done = db::query(
            "UPDATE predictions SET state = 'done', result = ?, report = ?, csv = ?, csv_components = ?,
             error = NULL, finished_at = ? WHERE id = ? AND state = 'pending'",
        )
        .bind(to_json("prediction result", result)?)
        .bind(to_json("prediction report", report)?)
        .bind(csv)
        .bind(csv_components)
        .bind(now_ms())
        .bind(id)
        .execute(tx.conn())
        .await
        .map_err(StoreError::db("store prediction result"))?;
        pending_or_transition(done.rows_affected(), id, "done")
    }

    /// Marks a pending prediction failed (inside the transaction that ends its job).
    pub async fn prediction_fail(&self, tx: &mut Tx, id: i64, error: &str) -> Result<()> {
        let done = db::query(
            "UPDATE predictions SET state = 'failed', error = ?, finished_at = ?
             WHERE id = ? AND state = 'pending'",
        )
        .bind(error)
        .bind(now_ms())
        .bind(id)
        .execute(tx.conn())
        .await
        .map_err(StoreError::db("store prediction failure"))?;
        pending_or_transition(done.rows_affected(), id, "failed")
    }

    /// The stored CSV text, `None` while the prediction is not done.
    pub async fn prediction_csv(&self, id: i64, kind: CsvKind) -> Result<Option<String>> {
        let sql = match kind {
            CsvKind::Intensity => "SELECT csv FROM predictions WHERE id = ?",
            CsvKind::Components => "SELECT csv_components FROM predictions WHERE id = ?",
        };
        let row: Option<Option<String>> = db::query(sql)
            .bind(id)
            .scalar_optional(self.pool())
            .await
            .map_err(StoreError::db("get prediction CSV"))?;
        row.ok_or(StoreError::NotFound {
            what: "prediction",
            id,
        })
    }

    /// Stores the `.npy` table of BRDF prediction `id` (its compute job, just before the
    /// transaction that ends the job; a rerun of the job replaces it).
    pub async fn prediction_npy_put(&self, id: i64, npy: &[u8]) -> Result<()> {
        db::query(
            "INSERT INTO prediction_tables (prediction_id, npy, created_at) VALUES (?, ?, ?)
             ON CONFLICT (prediction_id) DO UPDATE SET npy = excluded.npy, created_at = excluded.created_at",
        )
        .bind(id)
        .bind(npy)
        .bind(now_ms())
        .execute(self.pool())
        .await
        .map_err(StoreError::db("store BRDF table"))?;
        Ok(())
    }

    /// The `.npy` table of a done BRDF prediction; `None` while it is not done (or not a BRDF).
    pub async fn prediction_npy(&self, id: i64) -> Result<Option<Vec<u8>>> {
        let row: Option<Option<Vec<u8>>> = db::query(
            "SELECT t.npy FROM predictions p LEFT JOIN prediction_tables t ON t.prediction_id = p.id
             AND p.state = 'done' WHERE p.id = ?",
        )
        .bind(id)
        .scalar_optional(self.pool())
        .await
        .map_err(StoreError::db("get BRDF table"))?;
        row.ok_or(StoreError::NotFound {
            what: "prediction",
            id,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::samples::NewSample;
    use crate::store::testutil::{TestDb, test_dbs};

    #[tokio::test]
    async fn a_brdf_table_is_served_only_once_its_prediction_is_done() {
        for t in test_dbs().await {
            a_brdf_table_is_served_only_once_its_prediction_is_done_on(&t).await;
        }
    }

    async fn a_brdf_table_is_served_only_once_its_prediction_is_done_on(t: &TestDb) {
        let store = &t.store;
        let s = store
            .sample_create(NewSample {
                name: "s".into(),
                material: "Al".into(),
                notes: "".into(),
            })
            .await
            .unwrap();
        let mut tx = store.begin().await.unwrap();
        let id = store
            .prediction_insert(&mut tx, s.id, "macf", &serde_json::json!({"brdf": {}}), &[])
            .await
            .unwrap();
        tx.commit().await.unwrap();
        assert!(matches!(
            store.prediction_npy(id + 1000).await,
            Err(StoreError::NotFound { .. })
        ));
        assert_eq!(store.prediction_npy(id).await.unwrap(), None);
        // Every byte value survives (BLOB / BYTEA), and a rerun replaces the first table.
        let bytes: Vec<u8> = (0..=255u8).cycle().take(1000).collect();
        store.prediction_npy_put(id, b"first run").await.unwrap();
        store.prediction_npy_put(id, &bytes).await.unwrap();
        assert_eq!(
            store.prediction_npy(id).await.unwrap(),
            None,
            "pending: not served"
        );
        let empty = PredictedCurves {
            theta_l_deg: vec![],
            curves: vec![],
        };
        let mut tx = store.begin().await.unwrap();
        store
            .prediction_finish(&mut tx, id, &empty, &serde_json::json!({}), "csv", "csv")
            .await
            .unwrap();
        tx.commit().await.unwrap();
        assert_eq!(store.prediction_npy(id).await.unwrap(), Some(bytes));
    }
}
