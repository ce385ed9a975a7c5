//! Compute jobs: predictions. [`run`] loads the stored profile sets, builds the physics request
//! from the stored [`PredictionParams`] and runs `physics::predict` (or, for a BRDF request,
//! `physics::brdf` through [`super::brdf::compute`]) inside the service's own
//! [`ComputePool`] (entered from a blocking thread, never from the async runtime's threads);
//! the result is stored by `lifecycle::finish` in the same transaction that ends the job.
//!
//! Why a pool of its own: the physics parallelises with rayon, and on rayon's global pool a
//! prediction takes every core from the HTTP threads (status requests went from ~3 ms to over
//! 100 ms on two cores). The [`ComputePool`] is a bounded `rayon::ThreadPool` (so the physics'
//! `par_iter`s run on it, through `install`), and on Linux its threads run at a lower priority
//! (`nice`, plus `SCHED_BATCH`, which tells the scheduler they are CPU-bound and must not preempt
//! interactive threads on wake-up). The async threads then win every wake-up race, while the
//! prediction still gets every core the API leaves idle. The work is already chunked: each
//! (set, hz) spectrum and each evaluated angle is one rayon task, so no stage holds a core for
//! longer than one task, and the kernel preempts a low-priority task when an HTTP thread wakes.

use super::brdf::BrdfParams;
use super::lifecycle::PredictionResult;
use super::predictions::PhysicsOptions;
use crate::afm::{self, ChannelSelector};
use crate::physics::kirchhoff2d::{self, Kirchhoff2dPrediction};
use crate::physics::predict::AzimuthCurve;
use crate::physics::{self, Heightfield, Method, PredictRequest, Prediction};
use crate::queue::{Control, ControlRx, JobOutcome};
use crate::store::predictions::{PredictedCurve, PredictedCurves};
use crate::store::{Store, StoreError};
use num_complex::Complex64;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// The bounded, low-priority thread pool predictions run on (see the module doc). Cheap to
/// clone.
#[derive(Clone)]
pub struct ComputePool {
    pool: Arc<rayon::ThreadPool>,
}

impl std::fmt::Debug for ComputePool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ComputePool")
            .field("threads", &self.threads())
            .finish()
    }
}

/// The scheduling class of the compute pool's threads (Linux; `workers.compute_policy`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ComputePolicy {
    /// `SCHED_BATCH` at the pool's niceness (none at niceness 0): CPU-bound, never preempting
    /// others on wake-up, and at nice 10 weighted about 1/9 of a normal thread, so a
    /// prediction still gets a share of a core that other work keeps busy.
    #[default]
    Batch,
    /// `SCHED_IDLE`: the weakest fair-class weight, and any normal thread that wakes preempts
    /// it at once (the kernel checks this before anything else at wake-up), so a status
    /// request never waits for a compute thread to yield; the niceness is then irrelevant.
    /// The price: while other normal work keeps a core busy, the prediction gets almost none
    /// of it.
    Idle,
}

impl ComputePool {
    /// A pool of `threads` threads (0: one per available core) at niceness `nice` (0: the
    /// service's own priority; 1–19 lower) and scheduling class `policy`. `threads` bounds
    /// the cores a prediction may use.
    pub fn new(
        threads: usize,
        nice: i32,
        policy: ComputePolicy,
    ) -> Result<ComputePool, rayon::ThreadPoolBuildError> {
        let threads = if threads == 0 {
            std::thread::available_parallelism().map_or(1, |n| n.get())
        } else {
            threads
        };
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("gonio-compute-{i}"))
            .start_handler(move |_| lower_priority(nice, policy))
            .build()?;
        Ok(ComputePool {
            pool: Arc::new(pool),
        })
    }

    pub fn threads(&self) -> usize {
        self.pool.current_num_threads()
    }

    /// Runs `f` on the pool: rayon's parallel iterators inside `f` use this pool's threads.
    /// Blocks the calling thread; call it from `spawn_blocking`.
    pub fn install<R: Send>(&self, f: impl FnOnce() -> R + Send) -> R {
        self.pool.install(f)
    }
}

/// Lowers the calling thread's scheduling priority: `nice` and `SCHED_BATCH` (nothing at
/// niceness 0), or `SCHED_IDLE`, with the kernel's default time slice (a thread inherits its
/// creator's slice, and a pool created from an HTTP thread must not keep [`request_slice`]'s
/// short one; `sched_setscheduler` would keep it, so this is one `sched_setattr`). Per thread
/// on Linux. Failing is not an error (a container may forbid it); it is logged, and the pool
/// still bounds the threads.
fn lower_priority(nice: i32, policy: ComputePolicy) {
    if nice <= 0 && policy == ComputePolicy::Batch {
        return;
    }
    #[cfg(target_os = "linux")]
    {
        // Never raise priority: an already nicer service keeps its own niceness.
        let target = thread_nice().map_or(nice, |cur| cur.max(nice)).min(19);
        let result = match policy {
            ComputePolicy::Batch => set_sched(libc::SCHED_BATCH, target, 0),
            // The kernel resets the slice only when it sets a normal or batch policy (for
            // SCHED_IDLE it keeps the inherited one; a test caught it), so reset it first.
            ComputePolicy::Idle => set_sched(libc::SCHED_BATCH, target, 0)
                .and_then(|()| set_sched(libc::SCHED_IDLE, target, 0)),
        };
        if let Err(e) = result {
            tracing::warn!(error = %e, target, ?policy, "compute thread: lower priority refused");
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = (nice, policy);
}

/// `sched_setattr(2)` on the calling thread: a fair-class `policy` (`SCHED_OTHER`,
/// `SCHED_BATCH` or `SCHED_IDLE`), niceness `nice` and time slice `slice_ns` (0: the kernel's default;
/// Linux 6.12+ honours it, older kernels ignore it).
#[cfg(target_os = "linux")]
fn set_sched(policy: libc::c_int, nice: i32, slice_ns: u64) -> std::io::Result<()> {
    /// `struct sched_attr`, SCHED_ATTR_SIZE_VER0 (48 bytes), from `linux/sched/types.h`.
    #[repr(C)]
    struct SchedAttr {
        size: u32,
        sched_policy: u32,
        sched_flags: u64,
        sched_nice: i32,
        sched_priority: u32,
        sched_runtime: u64,
        sched_deadline: u64,
        sched_period: u64,
    }
    let attr = SchedAttr {
        size: std::mem::size_of::<SchedAttr>() as u32,
        sched_policy: policy as u32,
        sched_flags: 0,
        sched_nice: nice,
        sched_priority: 0,
        sched_runtime: slice_ns,
        sched_deadline: 0,
        sched_period: 0,
    };
    // SAFETY: sched_setattr(2) on the calling thread (pid 0) reads `attr`, a valid sched_attr
    // of the size it declares, and writes nothing.
    let rc = unsafe {
        libc::syscall(
            libc::SYS_sched_setattr,
            0 as libc::pid_t,
            &attr as *const SchedAttr,
            0 as libc::c_uint,
        )
    };
    if rc != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(())
}

/// The time slices, us, the kernel accepts for a fair-class thread (0 means its default).
pub const SLICE_US_RANGE: std::ops::RangeInclusive<u64> = 100..=100_000;

/// Asks the scheduler for a time slice of `us` microseconds for the calling thread (0: leave
/// it as it is). Called on every thread of the HTTP runtime; threads they create inherit it.
///
/// Why: Linux's fair scheduler (EEVDF, 6.6 and later) lets a running task keep its core until
/// its slice is used ("run to parity"), so a status request whose thread wakes while both
/// cores compute could wait up to a compute thread's slice (part of the paced clients' p99
/// tail in `gonio bench load`; most of the rest was allocator churn, [`keep_freed_memory`]).
/// Since 6.12 a task
/// may ask for a shorter slice (`sched_runtime` under `SCHED_OTHER`), which gives it an earlier
/// deadline and limits how long the running task is protected, so the HTTP thread preempts at
/// wake-up. Older kernels ignore the field. Failing is logged, never an error. The thread's
/// policy and niceness stay as they are.
pub fn request_slice(us: u64) {
    if us == 0 {
        return;
    }
    #[cfg(target_os = "linux")]
    {
        // SAFETY: sched_getscheduler on the calling thread.
        let policy = unsafe { libc::sched_getscheduler(0) };
        let policy = if policy == libc::SCHED_BATCH {
            policy
        } else {
            libc::SCHED_OTHER
        };
        let nice = thread_nice().unwrap_or(0);
        if let Err(e) = set_sched(policy, nice, us.saturating_mul(1000)) {
            tracing::warn!(error = %e, us, "HTTP thread: shorter scheduler slice refused");
        }
    }
}

/// Makes glibc's allocator keep freed memory for reuse instead of handing it back to the
/// kernel: no `mmap` for blocks under 1 GiB, no trimming of the heap top below 2 GiB
/// (`i32::MAX`, the largest value `mallopt` takes), and the heap grown 256 MiB at a time. Called once at the start of `gonio serve`.
///
/// Why: a prediction allocates and frees buffers of megabytes (the stored heights, per-hz
/// spectra, FFT scratch). By default glibc maps each of those afresh and unmaps it on free,
/// so every prediction faults its pages in again (zeroed by the kernel) and every unmap
/// takes the process's address-space lock and shoots down the other cores' TLBs; an HTTP
/// thread that allocates or faults meanwhile waits. In `gonio bench load` (paced, 1000 req/s)
/// that churn, not the scheduler, was most of the status requests' p99 under compute. The
/// price is that the process's resident memory stays at the peak of its largest prediction
/// until it exits. A deployment that sets glibc's own knobs (`MALLOC_MMAP_THRESHOLD_`,
/// `MALLOC_TRIM_THRESHOLD_`, `MALLOC_TOP_PAD_` or `GLIBC_TUNABLES`) keeps them: then nothing
/// is changed here. Returns whether the settings were applied.
pub fn keep_freed_memory() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        let own = [
            "MALLOC_MMAP_THRESHOLD_",
            "MALLOC_TRIM_THRESHOLD_",
            "MALLOC_TOP_PAD_",
            "GLIBC_TUNABLES",
        ];
        if own.iter().any(|k| std::env::var_os(k).is_some()) {
            return false;
        }
        // SAFETY: mallopt only sets the allocator's parameters; called before other threads
        // allocate concurrently (at start-up), though glibc locks it anyway.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 30) == 1
                && libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX) == 1
                && libc::mallopt(libc::M_TOP_PAD, 256 << 20) == 1
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    false
}

/// The calling thread's scheduler slice in microseconds as the kernel reports it
/// (`sched_getattr`; Linux, `None` elsewhere or on error). For tests and the benchmark.
pub fn thread_slice_us() -> Option<u64> {
    #[cfg(target_os = "linux")]
    {
        let mut buf = [0u64; 7];
        // SAFETY: sched_getattr(2) on the calling thread writes at most `size` (56) bytes into
        // `buf`, which holds 56.
        let rc = unsafe {
            libc::syscall(
                libc::SYS_sched_getattr,
                0 as libc::pid_t,
                buf.as_mut_ptr(),
                std::mem::size_of_val(&buf) as libc::c_uint,
                0 as libc::c_uint,
            )
        };
        if rc != 0 {
            return None;
        }
        // sched_runtime is the fourth u64 (after size/policy, flags, nice/priority).
        Some(buf[3] / 1000)
    }
    #[cfg(not(target_os = "linux"))]
    None
}

/// The calling thread's niceness (Linux; `None` elsewhere or on error). For tests and the
/// benchmark report.
pub fn thread_nice() -> Option<i32> {
    #[cfg(target_os = "linux")]
    {
        let tid = nix::unistd::gettid().as_raw();
        // getpriority may legitimately return -1: errno tells an error apart.
        nix::errno::Errno::clear();
        // SAFETY: a plain syscall on the calling thread's id.
        let n = unsafe { libc::getpriority(libc::PRIO_PROCESS, tid as libc::id_t) };
        if n == -1 && nix::errno::Errno::last_raw() != 0 {
            return None;
        }
        Some(n)
    }
    #[cfg(not(target_os = "linux"))]
    None
}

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
    /// A BRDF for arbitrary directions instead of θl curves (then `theta_l_deg` and
    /// `azimuths_deg` are empty and `theta_v_deg` is unused); absent in curve predictions and
    /// in rows stored before it existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub brdf: Option<BrdfParams>,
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
            interpolation: Default::default(),
            accuracy: Default::default(),
            microfacet: Default::default(),
        };
        self.physics.apply(&mut req);
        req
    }
}

/// Curves in interface units (degrees), the stored form of a [`Prediction`].
pub fn curves_of(p: &Prediction) -> PredictedCurves {
    stored_curves(&p.theta_l, &p.curves)
}

/// θl (rad) and per-azimuth curves in the stored form (degrees).
fn stored_curves(theta_l: &[f64], curves: &[AzimuthCurve]) -> PredictedCurves {
    PredictedCurves {
        theta_l_deg: theta_l.iter().map(|t| t.to_degrees()).collect(),
        curves: curves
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

/// One stored upload read back as a 2D map for the 2D Kirchhoff route.
#[derive(Clone, Debug)]
pub struct StoredMap {
    pub batch_id: i64,
    pub file_name: String,
    pub format: String,
    pub channel: String,
    /// Heights in um, missing points masked; labelled `batch <id>/<file name>`.
    pub field: Heightfield,
}

/// The maps of a prediction's batches and the azimuth they share.
#[derive(Clone, Debug)]
pub struct StoredMaps {
    pub maps: Vec<StoredMap>,
    /// Direction of the maps' x axis (their scan lines) on the sample, degrees.
    pub azimuth_deg: f64,
}

/// Why stored uploads cannot feed the 2D route.
#[derive(Debug)]
pub enum MapsError {
    Store(StoreError),
    /// Not a usable 2D map, or maps that do not go together; the text names batch and file.
    Unusable(String),
}

/// The channel selector a batch was uploaded with, parsed as the upload parsed it
/// (`service::samples`: a number is an index, other text a name, blank the default), so the
/// map is the channel the batch's profiles came from.
fn batch_selector(text: Option<&str>) -> Option<ChannelSelector> {
    let t = text?.trim();
    if t.is_empty() {
        return None;
    }
    Some(match t.parse::<usize>() {
        Ok(i) => ChannelSelector::Index(i),
        Err(_) => ChannelSelector::Name(t.to_string()),
    })
}

/// The raw uploads of `batch_ids` read back with the map reader of `gonio kirchhoff2d`
/// (`afm::read_bytes` → the batch's height channel → `afm::map::heightfield`, NaN points
/// masked). Line scans (fewer than 2 points along either axis) and batches scanned at
/// different azimuths are [`MapsError::Unusable`], naming the batch and file.
pub async fn stored_maps(store: &Store, batch_ids: &[i64]) -> Result<StoredMaps, MapsError> {
    let mut batches = Vec::with_capacity(batch_ids.len());
    for &bid in batch_ids {
        batches.push(store.afm_batch_get(bid).await.map_err(MapsError::Store)?);
    }
    let data = store.data_dir().clone();
    tokio::task::spawn_blocking(move || {
        let first = batches.first().ok_or_else(|| {
            MapsError::Unusable("kirchhoff2d: no AFM batches given".into())
        })?;
        let azimuth_deg = first.azimuth_deg;
        if let Some(other) = batches.iter().find(|b| b.azimuth_deg != azimuth_deg) {
            return Err(MapsError::Unusable(format!(
                "kirchhoff2d: batch {} scans at azimuth {}° and batch {} at {}°; the 2D route takes maps of one orientation (give batch_ids of one azimuth)",
                first.id, first.azimuth_deg, other.id, other.azimuth_deg
            )));
        }
        let mut maps = Vec::new();
        for b in &batches {
            let selector = batch_selector(b.channel.as_deref());
            for f in &b.files {
                let name = format!("batch {}, file {}", b.id, f.file_name);
                let bytes = std::fs::read(data.path(&f.raw_path)).map_err(|e| {
                    MapsError::Unusable(format!("{name}: the stored upload cannot be read: {e}"))
                })?;
                let scan = afm::read_bytes(&f.file_name, &bytes)
                    .map_err(|e| MapsError::Unusable(format!("{name}: {e}")))?;
                let ch = scan
                    .height_channel(selector.as_ref())
                    .map_err(|e| MapsError::Unusable(format!("{name}: {e}")))?;
                if ch.nx < 2 || ch.ny < 2 {
                    return Err(MapsError::Unusable(format!(
                        "{name}: a line scan ({} × {} points in channel `{}`), not a 2D height map; kirchhoff2d needs maps (line scans predict with \"method\": \"macf\" or \"microfacet\")",
                        ch.nx, ch.ny, ch.name
                    )));
                }
                let field = afm::map::heightfield(ch, format!("batch {}/{}", b.id, f.file_name))
                    .map_err(|e| {
                        MapsError::Unusable(format!(
                            "{name}: channel `{}` as a height map: {e}",
                            ch.name
                        ))
                    })?;
                maps.push(StoredMap {
                    batch_id: b.id,
                    file_name: f.file_name.clone(),
                    format: scan.format.to_string(),
                    channel: ch.name.clone(),
                    field,
                });
            }
        }
        Ok(StoredMaps { maps, azimuth_deg })
    })
    .await
    .map_err(|e| MapsError::Unusable(format!("map reader panicked: {e}")))?
}

/// One map of a 2D prediction's report.
#[derive(Serialize)]
struct ReportFile<'a> {
    batch_id: i64,
    file: &'a str,
    format: &'a str,
    channel: &'a str,
}

/// A 2D prediction's report: what was read, then the route's own report
/// (`Kirchhoff2dReport`: windows, masked windows and missing points per map, coherent
/// fractions, phase sampling, warnings, timings).
#[derive(Serialize)]
struct Kirchhoff2dJobReport<'a> {
    files: Vec<ReportFile<'a>>,
    /// The maps' x axis on the sample, degrees: each requested azimuth φ is read at φ − this
    /// in the maps' frame.
    map_azimuth_deg: f64,
    /// How missing points are handled.
    missing_points: &'static str,
    #[serde(flatten)]
    prediction: &'a kirchhoff2d::Kirchhoff2dReport,
}

/// The 2D route on the stored maps: the request's azimuths (sample frame) turned into the
/// maps' frame, `physics::kirchhoff2d`, the curves labelled in the sample frame again.
fn kirchhoff2d_and_write(
    maps: &StoredMaps,
    params: &PredictionParams,
    labels: &[String],
) -> Result<PredictionResult, String> {
    let mut req = params.request();
    req.azimuths = params
        .azimuths_deg
        .iter()
        .map(|a| (a - maps.azimuth_deg).to_radians())
        .collect();
    let opt = params.physics.kirchhoff2d.unwrap_or_default().options();
    let fields: Vec<Heightfield> = maps.maps.iter().map(|m| m.field.clone()).collect();
    let mut p: Kirchhoff2dPrediction =
        kirchhoff2d::kirchhoff2d(&fields, &req, &opt).map_err(|e| format!("kirchhoff2d: {e}"))?;
    for (c, a) in p.curves.iter_mut().zip(&params.azimuths_deg) {
        c.azimuth = a.to_radians();
    }
    let (csv, csv_components) = both_csvs(|out, components| p.write_csv(out, components, labels))?;
    let report = Kirchhoff2dJobReport {
        files: maps
            .maps
            .iter()
            .map(|m| ReportFile {
                batch_id: m.batch_id,
                file: &m.file_name,
                format: &m.format,
                channel: &m.channel,
            })
            .collect(),
        map_azimuth_deg: maps.azimuth_deg,
        missing_points: "masked, never interpolated: a window holding any missing point is left out whole (maps[].windows_masked, maps[].missing)",
        prediction: &p.report,
    };
    Ok(PredictionResult {
        curves: stored_curves(&p.theta_l, &p.curves),
        report: serde_json::to_value(&report).map_err(|e| e.to_string())?,
        csv,
        csv_components,
    })
}

/// Computes prediction `id`; `Err((error, transient))` when it cannot.
async fn compute(
    store: &Store,
    pool: &ComputePool,
    id: i64,
    control: &ControlRx,
) -> Result<PredictionResult, (String, bool)> {
    let internal = |e: StoreError| (e.to_string(), matches!(e, StoreError::Db { .. }));
    let row = store.prediction_get(id).await.map_err(internal)?;
    let params: PredictionParams = serde_json::from_value(row.params.clone())
        .map_err(|e| (format!("stored parameters unreadable: {e}"), false))?;
    if params.physics.method == Method::Kirchhoff2d {
        // The maps were checked when the prediction was queued; read again here (the job may
        // run much later, on another worker), and a failure still names the file.
        let maps = stored_maps(store, &row.batch_ids)
            .await
            .map_err(|e| match e {
                MapsError::Store(e) => internal(e),
                MapsError::Unusable(why) => (why, false),
            })?;
        let pool = pool.clone();
        let labels: Vec<String> = params.azimuths_deg.iter().map(|a| format!("{a}")).collect();
        return tokio::task::spawn_blocking(move || {
            pool.install(|| kirchhoff2d_and_write(&maps, &params, &labels))
        })
        .await
        .map_err(|e| (format!("kirchhoff2d worker panicked: {e}"), false))?
        .map_err(|e| (e, false));
    }
    let sets = store
        .afm_profile_sets(&row.batch_ids)
        .await
        .map_err(internal)?;
    // CPU-heavy and synchronous: a blocking thread enters the compute pool, so the API's
    // threads keep answering.
    let pool = pool.clone();
    if let Some(b) = params.brdf.clone() {
        let interpolation = params.physics.interpolation;
        let out = tokio::task::spawn_blocking(move || {
            pool.install(|| super::brdf::compute(&sets, &b, interpolation))
        })
        .await
        .map_err(|e| (format!("BRDF worker panicked: {e}"), false))?
        .map_err(|e| (e.to_string(), false))?;
        // The table first, outside the finishing transaction (it is read only once the
        // prediction is done, and a rerun replaces it).
        store
            .prediction_npy_put(id, &out.npy)
            .await
            .map_err(internal)?;
        return Ok(PredictionResult {
            curves: PredictedCurves {
                theta_l_deg: Vec::new(),
                curves: Vec::new(),
            },
            report: out.report,
            csv: out.csv,
            csv_components: out.csv_components,
        });
    }
    let labels: Vec<String> = params.azimuths_deg.iter().map(|a| format!("{a}")).collect();
    let req = params.request();
    let stop = StopOnCancel(control.clone());
    tokio::task::spawn_blocking(move || -> Result<PredictionResult, String> {
        pool.install(|| predict_and_write(&sets, &req, &labels, &stop))
    })
    .await
    .map_err(|e| (format!("prediction worker panicked: {e}"), false))?
    .map_err(|e| (e, false))
}

/// A cancel sent to the job (`POST /jobs/{id}/cancel`) as the physics' stop signal: the MACF
/// route asks between its stages and before each jackknife replicate, so a cancelled long
/// prediction gives its compute threads back within about one stage instead of running to
/// the end for a result that is thrown away.
struct StopOnCancel(ControlRx);

impl physics::Progress for StopOnCancel {
    fn update(&self, _: &str, _: usize, _: usize) {}
    fn cancelled(&self) -> bool {
        *self.0.borrow() == Control::Cancel
    }
}

fn predict_and_write(
    sets: &[physics::ProfileSet],
    req: &PredictRequest,
    labels: &[String],
    stop: &StopOnCancel,
) -> Result<PredictionResult, String> {
    let p = physics::predict_observed(sets, req, stop).map_err(|e| e.to_string())?;
    let (csv, csv_components) = both_csvs(|out, components| p.write_csv(out, components, labels))?;
    let report = serde_json::to_value(&p.report).map_err(|e| e.to_string())?;
    Ok(PredictionResult {
        curves: curves_of(&p),
        report,
        csv,
        csv_components,
    })
}

/// A prediction's CSV without and with the components (`write(out, components)`, the CLI's
/// writer of the route), as the stored result holds them.
fn both_csvs(
    write: impl Fn(&mut Vec<u8>, bool) -> std::io::Result<()>,
) -> Result<(String, String), String> {
    let text = |components| -> Result<String, String> {
        let mut out = Vec::new();
        write(&mut out, components).map_err(|e| e.to_string())?;
        Ok(String::from_utf8_lossy(&out).into_owned())
    };
    Ok((text(false)?, text(true)?))
}

/// Runs prediction job `id`. A cancel is honoured before it starts, between the MACF route's
/// stages ([`StopOnCancel`]) and after it ends (the result is then discarded); the microfacet,
/// BRDF and kirchhoff2d computations run to their end once started.
pub async fn run(
    store: &Store,
    pool: &ComputePool,
    prediction_id: i64,
    control: &ControlRx,
) -> (JobOutcome, Option<PredictionResult>) {
    let cancelled = |c: &ControlRx| *c.borrow() == Control::Cancel;
    if cancelled(control) {
        return (JobOutcome::Cancelled, None);
    }
    match compute(store, pool, prediction_id, control).await {
        Ok(_) | Err(_) if cancelled(control) => (JobOutcome::Cancelled, None),
        Ok(r) => (JobOutcome::Succeeded, Some(r)),
        Err((error, transient)) => (JobOutcome::Failed { error, transient }, None),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rayon::prelude::*;

    /// The kernel's (major, minor) version from uname, for features that depend on it.
    #[cfg(target_os = "linux")]
    fn kernel_version() -> (u32, u32) {
        let r = std::fs::read_to_string("/proc/sys/kernel/osrelease").unwrap();
        let mut it = r.split(|c: char| !c.is_ascii_digit());
        let major = it.next().and_then(|x| x.parse().ok()).unwrap_or(0);
        let minor = it.next().and_then(|x| x.parse().ok()).unwrap_or(0);
        (major, minor)
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn a_thread_gets_the_slice_it_asks_for_and_keeps_its_niceness() {
        if kernel_version() < (6, 12) {
            eprintln!(
                "skipped: custom fair-scheduler slices need Linux 6.12 ({:?} here)",
                kernel_version()
            );
            return;
        }
        std::thread::spawn(|| {
            let before = thread_slice_us().unwrap();
            // Lower this thread's priority first (always allowed), then ask for a slice:
            // sched_setattr must carry the niceness through, not reset it to 0.
            let tid = nix::unistd::gettid().as_raw();
            // SAFETY: setpriority on the calling thread's own id.
            assert_eq!(
                unsafe { libc::setpriority(libc::PRIO_PROCESS, tid as libc::id_t, 3) },
                0
            );
            request_slice(250);
            assert_eq!(thread_slice_us(), Some(250), "slice before: {before} us");
            assert_eq!(thread_nice(), Some(3));
            // 0 leaves the slice as it is.
            request_slice(0);
            assert_eq!(thread_slice_us(), Some(250));
            // Threads inherit the slice, but a compute pool's threads (SCHED_BATCH) go back
            // to the kernel's default: only the HTTP side asks to preempt.
            let pool = ComputePool::new(1, 7, ComputePolicy::Batch).unwrap();
            let inside = pool.install(thread_slice_us).unwrap();
            assert_eq!(inside, before, "compute thread slice");
        })
        .join()
        .unwrap();
    }

    #[test]
    fn the_pool_is_bounded_and_its_threads_run_at_lower_priority() {
        let pool = ComputePool::new(2, 7, ComputePolicy::Batch).unwrap();
        assert_eq!(pool.threads(), 2);
        // par_iter inside install runs on the pool's threads, not rayon's global pool.
        let names: std::collections::BTreeSet<String> = pool.install(|| {
            (0..64)
                .into_par_iter()
                .map(|_| {
                    std::thread::sleep(std::time::Duration::from_millis(1));
                    std::thread::current().name().unwrap_or("").to_string()
                })
                .collect()
        });
        assert!(
            names.iter().all(|n| n.starts_with("gonio-compute-")),
            "{names:?}"
        );
        assert_eq!(pool.install(rayon::current_num_threads), 2);
        #[cfg(target_os = "linux")]
        {
            let base = thread_nice().unwrap();
            let inside = pool.install(thread_nice).unwrap();
            // Niceness only goes up unprivileged, so the pool's thread is at max(base, 7).
            assert_eq!(inside, base.max(7), "pool thread niceness");
            // The caller's own priority is untouched.
            assert_eq!(thread_nice().unwrap(), base);
            // SAFETY: sched_getscheduler on the calling thread.
            let policy = pool.install(|| unsafe { libc::sched_getscheduler(0) });
            assert_eq!(policy, libc::SCHED_BATCH, "pool thread policy");
            assert_eq!(unsafe { libc::sched_getscheduler(0) }, libc::SCHED_OTHER);
        }
    }

    #[test]
    #[cfg(target_os = "linux")]
    fn an_idle_pool_runs_sched_idle_with_the_default_slice_and_leaves_the_caller_alone() {
        std::thread::spawn(|| {
            let before = thread_slice_us().unwrap();
            // A short slice on the creating thread must not reach the pool.
            request_slice(300);
            let pool = ComputePool::new(1, 0, ComputePolicy::Idle).unwrap();
            // SAFETY: sched_getscheduler on the calling thread.
            let policy = pool.install(|| unsafe { libc::sched_getscheduler(0) });
            assert_eq!(policy, libc::SCHED_IDLE, "pool thread policy");
            assert_eq!(pool.install(thread_slice_us).unwrap(), before, "pool slice");
            assert_eq!(unsafe { libc::sched_getscheduler(0) }, libc::SCHED_OTHER);
            // And at niceness 0 a batch pool is left at the caller's class.
            let plain = ComputePool::new(1, 0, ComputePolicy::Batch).unwrap();
            let policy = plain.install(|| unsafe { libc::sched_getscheduler(0) });
            assert_eq!(policy, libc::SCHED_OTHER, "batch pool at nice 0");
        })
        .join()
        .unwrap();
    }
}
