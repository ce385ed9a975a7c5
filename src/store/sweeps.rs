//! Sweeps and their measured points. Points go through the `synchronous=FULL` measurement
//! connection; `UNIQUE(sweep_id, step_index)` makes a duplicate point a hard error rather than
//! a silent second row, and resumption starts after the stored steps.

use super::sweep_state::{self, SweepState};
use super::{Result, Store, StoreError, Tx, from_json, now_ms, to_json};
use crate::instrument::camera::hdr::Roi;
use crate::store::db::{self, Row};
use serde::{Deserialize, Serialize};

/// A sweep to insert, already validated and expanded by the service.
#[derive(Clone, Debug)]
pub struct NewSweep<'a> {
    pub sample_id: i64,
    /// The full plan (defaults merged with the request), stored as submitted.
    pub plan: &'a serde_json::Value,
    pub theta_v_deg: f64,
    pub azimuths_deg: &'a [f64],
    pub total_steps: usize,
}

#[derive(Clone, Debug, Serialize)]
pub struct Sweep {
    pub id: i64,
    pub sample_id: i64,
    pub plan: serde_json::Value,
    pub theta_v_deg: f64,
    pub azimuths_deg: Vec<f64>,
    pub total_steps: i64,
    pub points_stored: i64,
    pub state: SweepState,
    pub last_error: Option<String>,
    pub created_at: i64,
    pub started_at: Option<i64>,
    pub finished_at: Option<i64>,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct SweepPoint {
    pub step_index: i64,
    pub azimuth_deg: f64,
    pub repeat_index: i64,
    pub theta_l_deg: f64,
    pub position_deg: f64,
    pub exposures_s: Vec<f64>,
    /// Counts per second summed over the ROI.
    pub flux: f64,
    pub sigma: f64,
    pub valid_pixels: i64,
    /// The fixed ROI of the sweep, pixels of the green mosaic.
    pub roi: Roi,
    pub frame_paths: Vec<String>,
    pub map_path: Option<String>,
    pub moved_at: i64,
    pub captured_at: i64,
}

fn row_to_sweep(r: &Row) -> Result<Sweep> {
    let state: String = r.get("state");
    Ok(Sweep {
        id: r.get("id"),
        sample_id: r.get("sample_id"),
        plan: from_json("sweep plan", r.get::<&str, _>("plan"))?,
        theta_v_deg: r.get("theta_v_deg"),
        azimuths_deg: from_json("sweep azimuths", r.get::<&str, _>("azimuths_deg"))?,
        total_steps: r.get("total_steps"),
        points_stored: r.get("points_stored"),
        state: SweepState::parse(&state)
            .ok_or_else(|| StoreError::Conflict(format!("unknown sweep state {state}")))?,
        last_error: r.get("last_error"),
        created_at: r.get("created_at"),
        started_at: r.get("started_at"),
        finished_at: r.get("finished_at"),
    })
}

impl Store {
    /// Inserts a queued sweep inside `tx` (with its job, by the service); returns its id.
    pub async fn sweep_insert(&self, tx: &mut Tx, new: &NewSweep<'_>) -> Result<i64> {
        db::query(
            "INSERT INTO sweeps (sample_id, plan, theta_v_deg, azimuths_deg, total_steps, state, created_at)
             VALUES (?, ?, ?, ?, ?, 'queued', ?) RETURNING id",
        )
        .bind(new.sample_id)
        .bind(to_json("sweep plan", new.plan)?)
        .bind(new.theta_v_deg)
        .bind(to_json("sweep azimuths", &new.azimuths_deg)?)
        .bind(new.total_steps as i64)
        .bind(now_ms())
        .scalar(tx.conn())
        .await
        .map_err(|e| match StoreError::db("create sweep")(e) {
            StoreError::Db { source: sqlx::Error::Database(d), .. }
                if d.is_foreign_key_violation() =>
            {
                StoreError::NotFound {
                    what: "sample",
                    id: new.sample_id,
                }
            }
            other => other,
        })
    }

    pub async fn sweep_get(&self, id: i64) -> Result<Sweep> {
        let r = db::query(SWEEP_BY_ID)
            .bind(id)
            .fetch_optional(self.pool())
            .await
            .map_err(StoreError::db("get sweep"))?
            .ok_or(StoreError::NotFound { what: "sweep", id })?;
        row_to_sweep(&r)
    }

    /// All sweeps, or those of one sample, newest first: at most `limit` with ids below
    /// `before`.
    pub async fn sweep_list(
        &self,
        sample_id: Option<i64>,
        before: Option<i64>,
        limit: u32,
    ) -> Result<Vec<Sweep>> {
        let rows = db::query(SWEEP_LIST)
            .bind(sample_id)
            .bind(before)
            .bind(i64::from(limit))
            .fetch_all(self.pool())
            .await
            .map_err(StoreError::db("list sweeps"))?;
        rows.iter().map(row_to_sweep).collect()
    }

    /// Moves sweep `id` to `to` inside `tx` if the table in [`sweep_state`] allows it from the
    /// state it is in; returns that state. Stamps `started_at` on the first run and
    /// `finished_at` on a final state; `error` replaces `last_error` when given. Only the
    /// service layer calls this, together with the change of the sweep's job.
    pub async fn sweep_transition(
        &self,
        tx: &mut Tx,
        id: i64,
        to: SweepState,
        error: Option<&str>,
    ) -> Result<SweepState> {
        let state: String = db::query("SELECT state FROM sweeps WHERE id = ?")
            .bind(id)
            .scalar_optional(tx.conn())
            .await
            .map_err(StoreError::db("read sweep state"))?
            .ok_or(StoreError::NotFound { what: "sweep", id })?;
        let from = SweepState::parse(&state)
            .ok_or_else(|| StoreError::Conflict(format!("sweep {id} has unknown state {state}")))?;
        if sweep_state::check(from, to).is_none() {
            return Err(StoreError::Transition {
                what: "sweep",
                id,
                from: from.as_str(),
                to: to.as_str(),
            });
        }
        let now = now_ms();
        db::query(
            "UPDATE sweeps SET state = ?1, last_error = coalesce(?2, last_error),
             started_at = CASE WHEN ?1 = 'running' THEN coalesce(started_at, ?3) ELSE started_at END,
             finished_at = CASE WHEN ?1 IN ('completed','aborted','failed') THEN ?3 ELSE NULL END
             WHERE id = ?4 AND state = ?5",
        )
        .bind(to.as_str())
        .bind(error)
        .bind(now)
        .bind(id)
        .bind(from.as_str())
        .execute(tx.conn())
        .await
        .map_err(StoreError::db("set sweep state"))?;
        Ok(from)
    }

    /// Stores one point durably (FULL sync) before the executor moves on.
    pub async fn sweep_point_insert(&self, sweep_id: i64, p: &SweepPoint) -> Result<()> {
        db::query(
            "INSERT INTO sweep_points (sweep_id, step_index, azimuth_deg, repeat_index, theta_l_deg, position_deg,
             exposures_s, flux, sigma, valid_pixels, roi, frame_paths, map_path, moved_at, captured_at, stored_at)
             VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
        )
        .bind(sweep_id)
        .bind(p.step_index)
        .bind(p.azimuth_deg)
        .bind(p.repeat_index)
        .bind(p.theta_l_deg)
        .bind(p.position_deg)
        .bind(to_json("exposures", &p.exposures_s)?)
        .bind(p.flux)
        .bind(p.sigma)
        .bind(p.valid_pixels)
        .bind(to_json("roi", &p.roi)?)
        .bind(to_json("frame paths", &p.frame_paths)?)
        .bind(&p.map_path)
        .bind(p.moved_at)
        .bind(p.captured_at)
        .bind(now_ms())
        .execute(self.measure_pool())
        .await
        .map_err(StoreError::db("store sweep point"))?;
        Ok(())
    }

    /// Every stored point in step order.
    pub async fn sweep_points(&self, sweep_id: i64) -> Result<Vec<SweepPoint>> {
        self.sweep_points_page(sweep_id, None, u32::MAX).await
    }

    /// Stored points in step order: at most `limit` with step indices above `after`.
    pub async fn sweep_points_page(
        &self,
        sweep_id: i64,
        after: Option<i64>,
        limit: u32,
    ) -> Result<Vec<SweepPoint>> {
        let rows = db::query(
            "SELECT * FROM sweep_points WHERE sweep_id = ?1 AND (?2 IS NULL OR step_index > ?2)
             ORDER BY step_index LIMIT ?3",
        )
        .bind(sweep_id)
        .bind(after)
        .bind(i64::from(limit))
        .fetch_all(self.pool())
        .await
        .map_err(StoreError::db("list sweep points"))?;
        rows.iter()
            .map(|r| {
                Ok(SweepPoint {
                    step_index: r.get("step_index"),
                    azimuth_deg: r.get("azimuth_deg"),
                    repeat_index: r.get("repeat_index"),
                    theta_l_deg: r.get("theta_l_deg"),
                    position_deg: r.get("position_deg"),
                    exposures_s: from_json("exposures", r.get::<&str, _>("exposures_s"))?,
                    flux: r.get("flux"),
                    sigma: r.get("sigma"),
                    valid_pixels: r.get("valid_pixels"),
                    roi: from_json("roi", r.get::<&str, _>("roi"))?,
                    frame_paths: from_json("frame paths", r.get::<&str, _>("frame_paths"))?,
                    map_path: r.get("map_path"),
                    moved_at: r.get("moved_at"),
                    captured_at: r.get("captured_at"),
                })
            })
            .collect()
    }

    /// Points stored over all sweeps (for metrics).
    pub async fn sweep_point_count(&self) -> Result<i64> {
        db::query("SELECT count(*) FROM sweep_points")
            .scalar(self.pool())
            .await
            .map_err(StoreError::db("count sweep points"))
    }

    /// Step indices already stored, ascending: what a resumed sweep skips.
    pub async fn sweep_stored_steps(&self, sweep_id: i64) -> Result<Vec<i64>> {
        db::query("SELECT step_index FROM sweep_points WHERE sweep_id = ? ORDER BY step_index")
            .bind(sweep_id)
            .scalars(self.measure_pool())
            .await
            .map_err(StoreError::db("list stored steps"))
    }
}

const SWEEP_BY_ID: &str =
    "SELECT s.*, (SELECT count(*) FROM sweep_points p WHERE p.sweep_id = s.id) AS points_stored
     FROM sweeps s WHERE s.id = ?";

const SWEEP_LIST: &str =
    "SELECT s.*, (SELECT count(*) FROM sweep_points p WHERE p.sweep_id = s.id) AS points_stored
     FROM sweeps s WHERE (?1 IS NULL OR s.sample_id = ?1) AND (?2 IS NULL OR s.id < ?2)
     ORDER BY s.id DESC LIMIT ?3";

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::samples::NewSample;
    use crate::store::testutil::{TestDb, test_dbs};

    fn point(step: i64) -> SweepPoint {
        SweepPoint {
            step_index: step,
            azimuth_deg: 0.0,
            repeat_index: 0,
            theta_l_deg: -24.6 + step as f64,
            position_deg: -24.6 + step as f64,
            exposures_s: vec![0.01, 0.1],
            flux: 100.0 * step as f64,
            sigma: 1.0,
            valid_pixels: 400,
            roi: Roi {
                x: 0,
                y: 0,
                w: 20,
                h: 20,
            },
            frame_paths: vec![format!("frames/{step}.dng")],
            map_path: None,
            moved_at: 1,
            captured_at: 2,
        }
    }

    #[tokio::test]
    async fn a_step_can_be_stored_only_once() {
        for t in test_dbs().await {
            a_step_can_be_stored_only_once_on(&t).await;
        }
    }

    async fn a_step_can_be_stored_only_once_on(t: &TestDb) {
        let (store, _dir) = (t.store.clone(), &t.dir);
        let s = store
            .sample_create(NewSample {
                name: "s".into(),
                material: "Al".into(),
                notes: "".into(),
            })
            .await
            .unwrap();
        let mut tx = store.begin().await.unwrap();
        let plan = serde_json::json!({});
        let id = store
            .sweep_insert(
                &mut tx,
                &NewSweep {
                    sample_id: s.id,
                    plan: &plan,
                    theta_v_deg: 24.6,
                    azimuths_deg: &[0.0],
                    total_steps: 3,
                },
            )
            .await
            .unwrap();
        tx.commit().await.unwrap();
        let sw = store.sweep_get(id).await.unwrap();
        store.sweep_point_insert(sw.id, &point(0)).await.unwrap();
        store.sweep_point_insert(sw.id, &point(1)).await.unwrap();
        let dup = store
            .sweep_point_insert(sw.id, &point(1))
            .await
            .unwrap_err();
        assert!(matches!(dup, StoreError::Conflict(_)), "{dup}");
        assert_eq!(store.sweep_stored_steps(sw.id).await.unwrap(), vec![0, 1]);
        assert_eq!(store.sweep_points(sw.id).await.unwrap()[1], point(1));
        assert_eq!(store.sweep_get(sw.id).await.unwrap().points_stored, 2);
        let mut tx = store.begin().await.unwrap();
        let from = store
            .sweep_transition(&mut tx, sw.id, SweepState::Running, None)
            .await
            .unwrap();
        tx.commit().await.unwrap();
        assert_eq!(from, SweepState::Queued);
        let got = store.sweep_get(sw.id).await.unwrap();
        assert_eq!(got.state, SweepState::Running);
        assert!(got.started_at.is_some() && got.finished_at.is_none());
        // The table refuses what it does not list, and nothing is written.
        let mut tx = store.begin().await.unwrap();
        let e = store
            .sweep_transition(&mut tx, sw.id, SweepState::Interrupted, None)
            .await
            .unwrap();
        assert_eq!(e, SweepState::Running);
        let e = store
            .sweep_transition(&mut tx, sw.id, SweepState::Paused, None)
            .await
            .unwrap_err();
        assert!(matches!(e, StoreError::Transition { .. }), "{e}");
        drop(tx);
        assert_eq!(
            store.sweep_get(sw.id).await.unwrap().state,
            SweepState::Running,
            "a dropped transaction rolls back"
        );
        assert_eq!(
            store.sweep_list(Some(s.id), None, 10).await.unwrap().len(),
            1
        );
        assert_eq!(
            store
                .sweep_list(Some(s.id + 1), None, 10)
                .await
                .unwrap()
                .len(),
            0
        );
        assert_eq!(
            store.sweep_list(None, Some(sw.id), 10).await.unwrap().len(),
            0
        );
        let page = store.sweep_points_page(sw.id, Some(0), 1).await.unwrap();
        assert_eq!(page.len(), 1);
        assert_eq!(page[0].step_index, 1);
    }
}
