//! Samples: a physical specimen (name, material, notes) that AFM batches, sweeps and
//! predictions hang off.

use super::{Result, Store, StoreError, now_ms};
use crate::store::db::{self, Row};
use serde::Serialize;

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Sample {
    pub id: i64,
    pub name: String,
    pub material: String,
    pub notes: String,
    pub created_at: i64,
    pub updated_at: i64,
}

/// Fields of a new sample, already validated by the caller.
#[derive(Clone, Debug)]
pub struct NewSample {
    pub name: String,
    pub material: String,
    pub notes: String,
}

/// A partial update; `None` leaves the field unchanged.
#[derive(Clone, Debug, Default)]
pub struct SampleUpdate {
    pub name: Option<String>,
    pub material: Option<String>,
    pub notes: Option<String>,
}

fn row_to_sample(r: &Row) -> Sample {
    Sample {
        id: r.get("id"),
        name: r.get("name"),
        material: r.get("material"),
        notes: r.get("notes"),
        created_at: r.get("created_at"),
        updated_at: r.get("updated_at"),
    }
}

impl Store {
    pub async fn sample_create(&self, s: NewSample) -> Result<Sample> {
        let now = now_ms();
        let row = db::query(
            "INSERT INTO samples (name, material, notes, created_at, updated_at) VALUES (?, ?, ?, ?, ?) RETURNING *",
        )
        .bind(&s.name)
        .bind(&s.material)
        .bind(&s.notes)
        .bind(now)
        .bind(now)
        .fetch_one(self.pool())
        .await
        .map_err(|e| match StoreError::db("create sample")(e) {
            StoreError::Conflict(_) => StoreError::Conflict(format!("a sample named {:?} already exists", s.name)),
            other => other,
        })?;
        Ok(row_to_sample(&row))
    }

    pub async fn sample_get(&self, id: i64) -> Result<Sample> {
        db::query("SELECT * FROM samples WHERE id = ?")
            .bind(id)
            .fetch_optional(self.pool())
            .await
            .map_err(StoreError::db("get sample"))?
            .map(|r| row_to_sample(&r))
            .ok_or(StoreError::NotFound { what: "sample", id })
    }

    /// Samples newest first: at most `limit` with ids below `before`.
    pub async fn sample_list(&self, before: Option<i64>, limit: u32) -> Result<Vec<Sample>> {
        let rows = db::query(
            "SELECT * FROM samples WHERE (?1 IS NULL OR id < ?1) ORDER BY id DESC LIMIT ?2",
        )
        .bind(before)
        .bind(i64::from(limit))
        .fetch_all(self.pool())
        .await
        .map_err(StoreError::db("list samples"))?;
        Ok(rows.iter().map(row_to_sample).collect())
    }

    pub async fn sample_update(&self, id: i64, u: SampleUpdate) -> Result<Sample> {
        let row = db::query(
            "UPDATE samples SET name = coalesce(?, name), material = coalesce(?, material),
             notes = coalesce(?, notes), updated_at = ? WHERE id = ? RETURNING *",
        )
        .bind(u.name)
        .bind(u.material)
        .bind(u.notes)
        .bind(now_ms())
        .bind(id)
        .fetch_optional(self.pool())
        .await
        .map_err(StoreError::db("update sample"))?;
        row.map(|r| row_to_sample(&r))
            .ok_or(StoreError::NotFound { what: "sample", id })
    }

    /// Deletes a sample with its AFM batches and predictions; refused while sweeps refer to it
    /// (measurements are not thrown away by accident).
    pub async fn sample_delete(&self, id: i64) -> Result<()> {
        let sweeps: i64 = db::query("SELECT count(*) FROM sweeps WHERE sample_id = ?")
            .bind(id)
            .scalar(self.pool())
            .await
            .map_err(StoreError::db("delete sample"))?;
        if sweeps > 0 {
            return Err(StoreError::Conflict(format!(
                "sample {id} has {sweeps} sweep(s); measurements are kept, so it cannot be deleted"
            )));
        }
        let done = db::query("DELETE FROM samples WHERE id = ?")
            .bind(id)
            .execute(self.pool())
            .await
            .map_err(StoreError::db("delete sample"))?;
        if done.rows_affected() == 0 {
            return Err(StoreError::NotFound { what: "sample", id });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::testutil::{TestDb, test_dbs};

    #[tokio::test]
    async fn crud_round_trip_and_unique_names() {
        for t in test_dbs().await {
            crud_round_trip_and_unique_names_on(&t).await;
        }
    }

    async fn crud_round_trip_and_unique_names_on(t: &TestDb) {
        let (store, _dir) = (t.store.clone(), &t.dir);
        let s = store
            .sample_create(NewSample {
                name: "Al-1".into(),
                material: "Al".into(),
                notes: "".into(),
            })
            .await
            .unwrap();
        assert_eq!(store.sample_get(s.id).await.unwrap(), s);
        let dup = store
            .sample_create(NewSample {
                name: "Al-1".into(),
                material: "Al".into(),
                notes: "".into(),
            })
            .await
            .unwrap_err();
        assert!(
            matches!(dup, StoreError::Conflict(ref m) if m.contains("Al-1")),
            "{dup}"
        );
        let u = store
            .sample_update(
                s.id,
                SampleUpdate {
                    notes: Some("polished".into()),
                    ..Default::default()
                },
            )
            .await
            .unwrap();
        assert_eq!((u.name.as_str(), u.notes.as_str()), ("Al-1", "polished"));
        assert_eq!(store.sample_list(None, 10).await.unwrap().len(), 1);
        store.sample_delete(s.id).await.unwrap();
        assert!(matches!(
            store.sample_get(s.id).await,
            Err(StoreError::NotFound { .. })
        ));
    }
}
