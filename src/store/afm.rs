//! AFM batches: files uploaded together for one sample and azimuth (one tilt batch). Each
//! file's raw bytes are kept as uploaded in the data dir; its parsed, tilt-removed profile set
//! is stored as a blob so predictions need not re-read the formats.

use super::files::safe_file_name;
use super::{Result, Store, StoreError, from_json, now_ms, to_json};
use crate::physics::ProfileSet;
use crate::store::db;
use serde::Serialize;

/// One file of a batch, as listed by the API (without heights).
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct AfmFile {
    pub id: i64,
    pub file_name: String,
    pub raw_path: String,
    pub format: String,
    pub channel: String,
    pub azimuth_deg: f64,
    pub dx_um: f64,
    pub lines: i64,
    pub points: i64,
}

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct AfmBatch {
    pub id: i64,
    pub sample_id: i64,
    pub name: String,
    pub azimuth_deg: f64,
    pub channel: Option<String>,
    pub stats: serde_json::Value,
    pub created_at: i64,
    pub files: Vec<AfmFile>,
}

/// A parsed file ready to store: everything already validated.
#[derive(Clone, Debug)]
pub struct NewAfmFile {
    pub file_name: String,
    pub raw: Vec<u8>,
    pub format: String,
    pub channel: String,
    pub profiles: ProfileSet,
}

#[derive(Clone, Debug)]
pub struct NewAfmBatch {
    pub sample_id: i64,
    pub name: String,
    pub azimuth_deg: f64,
    pub channel: Option<String>,
    pub stats: serde_json::Value,
    pub files: Vec<NewAfmFile>,
}

fn heights_blob(p: &ProfileSet) -> Vec<u8> {
    p.lines().flatten().flat_map(|h| h.to_le_bytes()).collect()
}

impl Store {
    /// Stores a whole batch or nothing: raw files are written first, then all rows in one
    /// transaction; on any failure the files written so far are removed again.
    pub async fn afm_batch_insert(&self, b: NewAfmBatch) -> Result<AfmBatch> {
        let now = now_ms();
        // A per-process sequence number too: two uploads to one sample in the same millisecond
        // (concurrent clients) must not share a directory, or the second overwrites the
        // first's files and a failure of one would delete the other's (the fault suite
        // uploads four at a time).
        static SEQ: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let seq = SEQ.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let stamp = format!("afm/{}/{now}-{}-{seq}", b.sample_id, std::process::id());
        let mut written = Vec::new();
        let result = async {
            let mut paths = Vec::new();
            for (i, f) in b.files.iter().enumerate() {
                let rel = format!("{stamp}/{i:03}-{}", safe_file_name(&f.file_name));
                let rel = self.data_dir().write_atomic(&rel, &f.raw)?;
                written.push(rel.clone());
                paths.push(rel);
            }
            let mut tx = self.begin().await?;
            let batch_id: i64 = db::query(
                "INSERT INTO afm_batches (sample_id, name, azimuth_deg, channel, stats, created_at)
                 VALUES (?, ?, ?, ?, ?, ?) RETURNING id",
            )
            .bind(b.sample_id)
            .bind(&b.name)
            .bind(b.azimuth_deg)
            .bind(&b.channel)
            .bind(to_json("batch stats", &b.stats)?)
            .bind(now)
            .scalar(tx.conn())
            .await
            .map_err(StoreError::db("insert AFM batch"))?;
            for (f, rel) in b.files.iter().zip(&paths) {
                db::query(
                    "INSERT INTO afm_profiles (batch_id, file_name, raw_path, format, channel, azimuth_deg,
                     dx_um, lines, points, heights) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                )
                .bind(batch_id)
                .bind(&f.file_name)
                .bind(rel)
                .bind(&f.format)
                .bind(&f.channel)
                .bind(f.profiles.azimuth.to_degrees())
                .bind(f.profiles.dx())
                .bind(f.profiles.len() as i64)
                .bind(f.profiles.points() as i64)
                .bind(heights_blob(&f.profiles))
                .execute(tx.conn())
                .await
                .map_err(StoreError::db("insert AFM profile"))?;
            }
            tx.commit().await?;
            Ok(batch_id)
        }
        .await;
        match result {
            Ok(id) => self.afm_batch_get(id).await,
            Err(e) => {
                for rel in &written {
                    self.data_dir().remove_quietly(rel);
                }
                Err(e)
            }
        }
    }

    pub async fn afm_batch_get(&self, id: i64) -> Result<AfmBatch> {
        let r = db::query("SELECT * FROM afm_batches WHERE id = ?")
            .bind(id)
            .fetch_optional(self.pool())
            .await
            .map_err(StoreError::db("get AFM batch"))?
            .ok_or(StoreError::NotFound {
                what: "AFM batch",
                id,
            })?;
        let files = db::query(
            "SELECT id, file_name, raw_path, format, channel, azimuth_deg, dx_um, lines, points
             FROM afm_profiles WHERE batch_id = ? ORDER BY id",
        )
        .bind(id)
        .fetch_all(self.pool())
        .await
        .map_err(StoreError::db("get AFM batch files"))?
        .iter()
        .map(|f| AfmFile {
            id: f.get("id"),
            file_name: f.get("file_name"),
            raw_path: f.get("raw_path"),
            format: f.get("format"),
            channel: f.get("channel"),
            azimuth_deg: f.get("azimuth_deg"),
            dx_um: f.get("dx_um"),
            lines: f.get("lines"),
            points: f.get("points"),
        })
        .collect();
        Ok(AfmBatch {
            id,
            sample_id: r.get("sample_id"),
            name: r.get("name"),
            azimuth_deg: r.get("azimuth_deg"),
            channel: r.get("channel"),
            stats: from_json("batch stats", r.get::<&str, _>("stats"))?,
            created_at: r.get("created_at"),
            files,
        })
    }

    /// Batch ids of a sample, oldest first.
    pub async fn afm_batch_ids(&self, sample_id: i64) -> Result<Vec<i64>> {
        db::query("SELECT id FROM afm_batches WHERE sample_id = ? ORDER BY id")
            .bind(sample_id)
            .scalars(self.pool())
            .await
            .map_err(StoreError::db("list AFM batches"))
    }

    /// A sample's batches newest first: at most `limit` with ids below `before`.
    pub async fn afm_batch_list(
        &self,
        sample_id: i64,
        before: Option<i64>,
        limit: u32,
    ) -> Result<Vec<AfmBatch>> {
        let ids: Vec<i64> = db::query(
            "SELECT id FROM afm_batches WHERE sample_id = ?1 AND (?2 IS NULL OR id < ?2)
             ORDER BY id DESC LIMIT ?3",
        )
        .bind(sample_id)
        .bind(before)
        .bind(i64::from(limit))
        .scalars(self.pool())
        .await
        .map_err(StoreError::db("list AFM batches"))?;
        let mut out = Vec::new();
        for id in ids {
            out.push(self.afm_batch_get(id).await?);
        }
        Ok(out)
    }

    /// The stored profile sets of `batch_ids`, in upload order. The rows are fetched on the
    /// async runtime, but their heights (a few MB of little-endian f64 per file) are decoded on
    /// a blocking thread: done on the runtime's own threads, that work stalled the status
    /// requests that shared those threads while a prediction started (`gonio bench load`).
    pub async fn afm_profile_sets(&self, batch_ids: &[i64]) -> Result<Vec<ProfileSet>> {
        let mut stored = Vec::new();
        for &bid in batch_ids {
            let batch_name: String = db::query("SELECT name FROM afm_batches WHERE id = ?")
                .bind(bid)
                .scalar_optional(self.pool())
                .await
                .map_err(StoreError::db("load profiles"))?
                .ok_or(StoreError::NotFound {
                    what: "AFM batch",
                    id: bid,
                })?;
            let rows = db::query(
                "SELECT file_name, azimuth_deg, dx_um, points, heights FROM afm_profiles WHERE batch_id = ? ORDER BY id",
            )
            .bind(bid)
            .fetch_all(self.pool())
            .await
            .map_err(StoreError::db("load profiles"))?;
            for r in rows {
                stored.push(StoredProfiles {
                    label: r.get("file_name"),
                    azimuth_deg: r.get("azimuth_deg"),
                    batch: batch_name.clone(),
                    dx_um: r.get("dx_um"),
                    points: r.get("points"),
                    heights: r.get("heights"),
                });
            }
        }
        tokio::task::spawn_blocking(move || {
            stored.into_iter().map(StoredProfiles::decode).collect()
        })
        .await
        .map_err(|e| StoreError::Conflict(format!("decoding stored profiles failed: {e}")))?
    }
}

/// One `afm_profiles` row as fetched: the heights still the stored blob.
struct StoredProfiles {
    label: String,
    azimuth_deg: f64,
    batch: String,
    dx_um: f64,
    points: i64,
    heights: Vec<u8>,
}

impl StoredProfiles {
    /// The profile set: the blob read as little-endian f64 straight into the set's one
    /// row-major buffer (`points` per line). A blob that is not whole lines of 8-byte values is
    /// refused naming the file.
    fn decode(self) -> Result<ProfileSet> {
        let unusable = |why: String| {
            StoreError::Conflict(format!(
                "stored profiles of {} are unusable: {why}",
                self.label
            ))
        };
        if !self.heights.len().is_multiple_of(8) {
            return Err(unusable(format!(
                "the heights blob holds {} bytes, not whole 8-byte values",
                self.heights.len()
            )));
        }
        let points = usize::try_from(self.points)
            .map_err(|_| unusable(format!("{} points per line", self.points)))?;
        let heights: Vec<f64> = self
            .heights
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().expect("8-byte chunk")))
            .collect();
        ProfileSet::from_rows(
            self.label.clone(),
            self.azimuth_deg.to_radians(),
            self.batch.clone(),
            self.dx_um,
            points,
            heights,
        )
        .map_err(|e| unusable(e.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::samples::NewSample;
    use crate::store::testutil::{TestDb, test_dbs};

    #[tokio::test]
    async fn batch_round_trips_profiles_and_keeps_raw_bytes() {
        for t in test_dbs().await {
            batch_round_trips_profiles_and_keeps_raw_bytes_on(&t).await;
        }
    }

    async fn batch_round_trips_profiles_and_keeps_raw_bytes_on(t: &TestDb) {
        let (store, dir) = (t.store.clone(), &t.dir);
        let s = store
            .sample_create(NewSample {
                name: "s".into(),
                material: "Al".into(),
                notes: "".into(),
            })
            .await
            .unwrap();
        let lines = vec![vec![0.1, -0.2, 0.3, 0.05], vec![1.0, 2.0, 3.0, 4.5]];
        let p = ProfileSet::new("a.gsf", 0.5, "b1", 0.25, &lines).unwrap();
        let b = store
            .afm_batch_insert(NewAfmBatch {
                sample_id: s.id,
                name: "b1".into(),
                azimuth_deg: 0.5f64.to_degrees(),
                channel: None,
                stats: serde_json::json!({"lines": 2}),
                files: vec![NewAfmFile {
                    file_name: "../a.gsf".into(),
                    raw: b"raw bytes".to_vec(),
                    format: "Gwyddion Simple Field".into(),
                    channel: "Height".into(),
                    profiles: p.clone(),
                }],
            })
            .await
            .unwrap();
        assert_eq!(b.files.len(), 1);
        assert_eq!(
            std::fs::read(dir.path().join(&b.files[0].raw_path)).unwrap(),
            b"raw bytes"
        );
        let back = store.afm_profile_sets(&[b.id]).await.unwrap();
        assert_eq!(back.len(), 1);
        assert_eq!(back[0].line(1), p.line(1));
        assert!((back[0].azimuth - 0.5).abs() < 1e-12);
        assert_eq!(back[0].batch, "b1");
    }
}
