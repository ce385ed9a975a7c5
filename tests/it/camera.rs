//! Integration tests: camera. The simulated camera renders known flux into real DNG files; the
//! production pipeline (rawler decode → green sites → HDR → ROI sum) must recover it. The
//! simulation's noise-free expected signal is the independent truth.

use gonio::instrument::camera::bracket::BracketPolicy;
use gonio::instrument::camera::hdr::{self, HdrError, HdrOptions, Roi};
use gonio::instrument::camera::sim::{SimCamera, SimCameraConfig};
use gonio::instrument::camera::{CameraBackend, CameraConfig, CameraHandle, RawFrame};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

const THETA_V: f64 = 24.6;
const FLOOR: f64 = 1.0e-4;

/// A specular lobe at θl = −θv with a diffuse floor: Φ spans 10⁴.
fn lobe(theta_deg: f64) -> f64 {
    FLOOR + (1.0 - FLOOR) * (-((theta_deg + THETA_V) / 6.0).powi(2)).exp()
}

/// The stage angle shared by the test (which "moves" it) and the simulated camera.
#[derive(Clone, Default)]
struct Stage(Arc<AtomicU64>);

impl Stage {
    fn set(&self, deg: f64) {
        self.0.store(deg.to_bits(), Ordering::SeqCst);
    }
    fn source(&self) -> Arc<dyn Fn() -> f64 + Send + Sync> {
        let a = self.0.clone();
        Arc::new(move || f64::from_bits(a.load(Ordering::SeqCst)))
    }
}

fn sim(stage: &Stage, seed: u64) -> SimCamera {
    let cfg = SimCameraConfig {
        seed,
        ..Default::default()
    };
    SimCamera::new(cfg, stage.source(), Arc::new(lobe))
}

fn options() -> HdrOptions {
    let sim = SimCameraConfig::default();
    let mut o = CameraConfig::default().hdr_options();
    o.noise.gain_e_per_dn = sim.gain_e_per_dn;
    o.noise.read_noise_dn = sim.read_noise_dn;
    o
}

async fn bounded<T>(f: impl std::future::Future<Output = T>) -> T {
    tokio::time::timeout(Duration::from_secs(60), f)
        .await
        .expect("camera call hung")
}

#[tokio::test]
async fn round_trip_recovers_known_flux_within_one_percent_over_four_decades() {
    let stage = Stage::default();
    // A reference copy with the same seed gives the analytic expected signal (same speckle).
    let truth = sim(&stage, 11);
    let cam = CameraHandle::spawn(Box::new(sim(&stage, 11)));
    let exposures = [1.0 / 4000.0, 1.0 / 500.0, 1.0 / 60.0, 1.0 / 8.0, 1.0];
    let opts = options();
    let mut roi: Option<Roi> = None;
    let mut saturated_long = 0usize;
    let angles = [
        -THETA_V, -20.0, -30.0, -14.0, -36.0, -8.0, -45.0, 0.0, 20.0, 40.0,
    ];
    let mut ratios = Vec::new();
    for &theta in &angles {
        stage.set(theta);
        let mut frames: Vec<RawFrame> = Vec::new();
        for &t in &exposures {
            frames.push(bounded(cam.capture(t)).await.unwrap());
        }
        let (est, _map, used) = hdr::measure_with(&frames, roi, &opts).unwrap();
        let roi_now = *roi.get_or_insert(used);
        assert_eq!(used, roi_now, "the ROI stays fixed over the sweep");
        // Count ROI sites that really saturate in the long exposures at this angle.
        for f in &frames[2..] {
            let g = hdr::decode_green(&f.bytes, &f.file_name, Some(f.exposure_s), &opts).unwrap();
            for y in roi_now.y..roi_now.y + roi_now.h {
                for x in roi_now.x..roi_now.x + roi_now.w {
                    saturated_long += g.saturated[y * g.width + x] as usize;
                }
            }
        }
        let expected = truth.expected_flux(theta, &roi_now);
        let ratio = est.phi / expected;
        assert_eq!(
            est.saturated_pixels, 0,
            "θl {theta}: ROI saturated in every exposure"
        );
        assert_eq!(est.valid_pixels, roi_now.w * roi_now.h / 2);
        assert!(
            (ratio - 1.0).abs() <= 0.01,
            "θl {theta}: Φ {} vs expected {expected} ({ratio})",
            est.phi
        );
        // The stated uncertainty is consistent with the actual error.
        assert!(
            (est.phi - expected).abs() <= 5.0 * est.sigma + 1e-3 * expected,
            "θl {theta}: σ {}",
            est.sigma
        );
        ratios.push((theta, lobe(theta), ratio));
    }
    let span = lobe(-THETA_V) / lobe(40.0);
    assert!(span > 9.0e3, "dynamic range covered: {span}");
    assert!(
        saturated_long > 1000,
        "the long exposures must saturate at bright angles"
    );
    // The ROI was placed on the highlight: the simulated beam centre.
    let r = roi.unwrap();
    let (cx, cy) = (r.x as f64 + r.w as f64 / 2.0, r.y as f64 + r.h as f64 / 2.0);
    assert!(
        (cx - 128.0).abs() <= 4.0 && (cy - 96.0).abs() <= 4.0,
        "ROI {r}"
    );
}

#[test]
fn stated_sigma_matches_the_scatter_of_repeated_measurements() {
    let stage = Stage::default();
    stage.set(-10.0);
    let mut cam = sim(&stage, 5);
    let opts = options();
    let roi = Roi {
        x: 112,
        y: 80,
        w: 32,
        h: 32,
    };
    let exposures = [1.0 / 2000.0, 1.0 / 250.0];
    let mut phis = Vec::new();
    let mut sigmas = Vec::new();
    for _ in 0..24 {
        let frames: Vec<RawFrame> = exposures.iter().map(|&t| cam.capture(t).unwrap()).collect();
        let (est, _, _) = hdr::measure_with(&frames, Some(roi), &opts).unwrap();
        phis.push(est.phi);
        sigmas.push(est.sigma);
    }
    let n = phis.len() as f64;
    let mean = phis.iter().sum::<f64>() / n;
    let sd = (phis.iter().map(|p| (p - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
    let sigma = sigmas.iter().sum::<f64>() / n;
    // 24 samples: the sample sd is within ±35 % of the truth with high probability.
    assert!(
        sd / sigma > 0.65 && sd / sigma < 1.35,
        "scatter {sd} vs stated {sigma}"
    );
}

/// Runs a sweep the way the executor does: bracket from the previous step, capture, measure,
/// and retake shorter frames while the ROI is saturated. Returns the number of retakes.
fn bracketed_sweep(angles: &[f64], seed: u64) -> usize {
    let stage = Stage::default();
    let truth = sim(&stage, seed);
    let mut cam = sim(&stage, seed);
    let policy = BracketPolicy::default();
    let opts = options();
    let mut roi = None;
    let mut prev: Option<(hdr::FluxEstimate, Vec<f64>)> = None;
    let mut retakes = 0;
    for &theta in angles {
        stage.set(theta);
        let mut exposures = match &prev {
            None => policy.first(),
            Some((e, ts)) => policy.next(e, ts, e.saturated_fraction()),
        };
        assert!(exposures.len() <= policy.max_frames && !exposures.is_empty());
        let mut frames: Vec<RawFrame> =
            exposures.iter().map(|&t| cam.capture(t).unwrap()).collect();
        let planned_shortest = exposures[0];
        let mut attempts = 0;
        let est = loop {
            let retake = match hdr::measure_with(&frames, roi, &opts) {
                Ok((est, _, used)) => {
                    roi.get_or_insert(used);
                    let t = policy.retake_shorter(est.saturated_pixels, &exposures);
                    match t.or_else(|| policy.retake_longer(&est, &exposures)) {
                        Some(t) if attempts < 4 => t,
                        _ => break est,
                    }
                }
                Err(HdrError::NoValidPixels { saturated, .. }) if attempts < 4 => policy
                    .retake_shorter(saturated, &exposures)
                    .expect("shutter range exhausted"),
                Err(e) => panic!("θl {theta}: {e}"),
            };
            attempts += 1;
            retakes += 1;
            frames.push(cam.capture(retake).unwrap());
            exposures.push(retake);
            exposures.sort_by(f64::total_cmp);
        };
        // Every ROI site has an unsaturated exposure; the mean is above the noise floor in the
        // longest exposure; Φ is right.
        assert_eq!(
            est.saturated_pixels, 0,
            "θl {theta}: exposures {exposures:?}"
        );
        if prev.is_some() && exposures[0] == planned_shortest {
            assert!(
                est.peak_rate * exposures[0] <= 0.9 * est.range_dn,
                "θl {theta}: {exposures:?}"
            );
        }
        let tl = *exposures.last().unwrap();
        assert!(
            est.mean_rate * tl >= policy.noise_floor_dn,
            "θl {theta}: mean {} DN",
            est.mean_rate * tl
        );
        let expected = truth.expected_flux(theta, &roi.unwrap());
        assert!(
            (est.phi / expected - 1.0).abs() <= 0.01,
            "θl {theta}: {} ± {} vs {expected}",
            est.phi,
            est.sigma
        );
        prev = Some((est, exposures));
    }
    retakes
}

#[test]
fn bracketing_keeps_every_step_unsaturated_over_a_sweep_spanning_four_decades() {
    // Denser steps near specular, as a real sweep plan has them.
    let mut angles = Vec::new();
    let mut theta = -80.0;
    while theta <= 40.0 {
        angles.push(theta);
        theta += if (theta + THETA_V).abs() < 15.0 {
            1.0
        } else {
            2.0
        };
    }
    let (lo, hi) = angles.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), &t| {
        (lo.min(lobe(t)), hi.max(lobe(t)))
    });
    assert!(hi / lo > 9.0e3, "sweep spans {}", hi / lo);
    assert_eq!(
        bracketed_sweep(&angles, 3),
        0,
        "the policy alone kept every step unsaturated"
    );
}

#[test]
fn a_coarse_sweep_that_outruns_the_headroom_is_rescued_by_retakes() {
    // 5° steps: Φ rises more than `headroom` times between some steps.
    let angles: Vec<f64> = (0..=24).map(|k| -80.0 + 5.0 * k as f64).collect();
    assert!(bracketed_sweep(&angles, 4) > 0);
}

#[tokio::test]
async fn handle_reports_identity_and_health_of_the_sim() {
    let stage = Stage::default();
    let cam = CameraHandle::spawn(Box::new(sim(&stage, 1)));
    let info = bounded(cam.identify()).await.unwrap();
    assert_eq!(info.port, "sim");
    bounded(cam.configure(&CameraConfig::default()))
        .await
        .unwrap();
    let bad = CameraConfig {
        roi_size: 0,
        ..Default::default()
    };
    let err = bounded(cam.configure(&bad)).await.unwrap_err();
    assert!(err.to_string().contains("roi_size"), "{err}");
    assert!(bounded(cam.health()).await.unwrap().ok);
}

/// Field failures injected into the simulated camera reach the caller as the right errors, and
/// the actor recovers: busy is retried, a hang times out, an unplugged camera says so.
#[tokio::test]
async fn simulated_faults_are_retried_timed_out_or_reported() {
    use gonio::instrument::camera::CameraError;
    use gonio::instrument::camera::sim::SimFault;

    let stage = Stage::default();
    let camera = sim(&stage, 2);
    let faults = camera.faults();
    let cfg = CameraConfig {
        capture_timeout_s: 0.3,
        call_timeout_s: 5.0,
        busy_retries: 3,
        ..Default::default()
    };
    let cam = CameraHandle::spawn_with(Box::new(camera), &cfg);

    faults.inject(SimFault::Busy(2));
    let frame = bounded(cam.capture(0.001))
        .await
        .expect("busy twice is retried");
    assert_eq!(frame.exposure_s, 0.001);

    // The deadline is 0.3 s + exposure + 0.6 s of busy backoff.
    faults.inject(SimFault::Hang(Duration::from_millis(2000)));
    let err = bounded(cam.capture(0.001)).await.unwrap_err();
    assert!(
        matches!(err, CameraError::Timeout { ref op, .. } if op == "capture"),
        "{err:?}"
    );
    // Once the hung call returns, captures work again.
    bounded(async {
        while cam.capture(0.001).await.is_err() {
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    })
    .await;

    faults.inject(SimFault::Unplugged);
    let err = bounded(cam.identify()).await.unwrap_err();
    assert!(matches!(err, CameraError::Io { .. }), "{err:?}");
    faults.replug();
    assert_eq!(bounded(cam.identify()).await.unwrap().port, "sim");
}

/// The ROI lands on the beam wherever it is, stays inside the frame at the border, and bad sizes
/// or a dark frame are errors that say so.
#[test]
fn roi_is_placed_on_the_highlight_and_kept_inside_the_frame() {
    let opts = options();
    let shoot = |center: (f64, f64), reflect: f64| {
        let cfg = SimCameraConfig {
            beam_center: Some(center),
            beam_radius_px: 20.0,
            seed: 8,
            ..Default::default()
        };
        let mut cam = SimCamera::new(cfg, Arc::new(|| 0.0), Arc::new(move |_| reflect));
        let frames: Vec<RawFrame> = [1.0 / 4000.0, 1.0 / 500.0]
            .iter()
            .map(|&t| cam.capture(t).unwrap())
            .collect();
        let greens: Vec<_> = frames
            .iter()
            .map(|f| hdr::decode_green(&f.bytes, &f.file_name, Some(f.exposure_s), &opts).unwrap())
            .collect();
        hdr::combine(&greens, &opts.noise).unwrap()
    };
    let map = shoot((60.0, 150.0), 1.0);
    let roi = hdr::find_roi(&map, 32).unwrap();
    let (cx, cy) = (roi.x as f64 + 16.0, roi.y as f64 + 16.0);
    assert!(
        (cx - 60.0).abs() <= 3.0 && (cy - 150.0).abs() <= 3.0,
        "{roi}"
    );
    assert_eq!((roi.x % 2, roi.y % 2), (0, 0), "aligned to the CFA period");

    let corner = hdr::find_roi(&shoot((6.0, 186.0), 1.0), 32).unwrap();
    assert_eq!((corner.x, corner.y + corner.h), (0, 192), "{corner}");

    assert!(matches!(
        hdr::find_roi(&map, 400),
        Err(HdrError::RoiTooLarge { .. })
    ));
    let err = hdr::flux(
        &map,
        &Roi {
            x: 250,
            y: 0,
            w: 32,
            h: 32,
        },
    )
    .unwrap_err();
    assert!(err.to_string().contains("does not fit"), "{err}");
}

/// `gonio hdr` end to end on simulated DNG files, against the in-process pipeline and the truth.
#[test]
fn gonio_hdr_cli_prints_flux_sigma_and_valid_pixels() {
    let stage = Stage::default();
    stage.set(-THETA_V);
    let mut cam = sim(&stage, 9);
    let truth = sim(&stage, 9);
    let dir = tempfile::tempdir().unwrap();
    let mut args = Vec::new();
    let mut frames = Vec::new();
    for (t, label) in [
        (1.0 / 4000.0, "1/4000"),
        (1.0 / 500.0, "0.002"),
        (1.0 / 60.0, "1/60"),
    ] {
        let f = cam.capture(t).unwrap();
        let path = dir.path().join(&f.file_name);
        std::fs::write(&path, &f.bytes).unwrap();
        args.push(format!("{}@{label}", path.display()));
        frames.push(f);
    }
    let roi = Roi {
        x: 112,
        y: 80,
        w: 32,
        h: 32,
    };
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_gonio"))
        .arg("hdr")
        .arg("--roi")
        .arg(roi.to_string())
        .arg("--json")
        .args(&args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let phi = v["phi"].as_f64().unwrap();
    let (est, _, _) =
        hdr::measure_with(&frames, Some(roi), &CameraConfig::default().hdr_options()).unwrap();
    assert!(
        (phi / est.phi - 1.0).abs() < 1e-9,
        "CLI {phi} vs library {}",
        est.phi
    );
    assert!((phi / truth.expected_flux(-THETA_V, &roi) - 1.0).abs() <= 0.01);
    assert_eq!(v["valid_pixels"].as_u64(), Some(512));
    assert!(v["sigma"].as_f64().unwrap() > 0.0);

    // Without --roi: the ROI is placed on the highlight and printed; the EXIF exposure is used.
    let plain: Vec<String> = args
        .iter()
        .map(|a| a.rsplit_once('@').unwrap().0.to_string())
        .collect();
    let save = dir.path().join("maps");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_gonio"))
        .arg("hdr")
        .arg("--save")
        .arg(&save)
        .args(&plain)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        text.contains("phi")
            && text.contains("sigma")
            && text.contains("placed on the beam highlight"),
        "{text}"
    );
    assert!(save.join("hdr.npy").exists() && save.join("hdr.preview.png").exists());

    // A file that is not raw: exit code 2 and the file named.
    let junk = dir.path().join("junk.nef");
    std::fs::write(&junk, b"not a raw file").unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_gonio"))
        .args(["hdr", &format!("{}@0.01", junk.display())])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("junk.nef"));
}
