//! Integration tests: the real service on 127.0.0.1:0 with the emulated motor (APT over a PTY)
//! and the simulated camera, driven over HTTP. The crash tests run the real binary as a child
//! process and kill it. Every wait is bounded.

use gonio::afm::{self, Channel};
use gonio::api::server::{self, RunningServer};
use gonio::config::Config;
use gonio::physics::synth;
use reqwest::StatusCode;
use reqwest::multipart::{Form, Part};
use serde_json::{Value, json};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;
use tokio::time::timeout;

pub(crate) const KEY: &str = "it-key-0123456789";
/// The simulated surface of `[sim]` in config/default.toml: σ = 0.2 um, T = 2 um.
const SIGMA_UM: f64 = 0.2;
const T_UM: f64 = 2.0;

pub(crate) fn test_config(dir: &Path) -> Config {
    let mut cfg = Config {
        listen: "127.0.0.1:0".parse().unwrap(),
        data_dir: dir.to_path_buf(),
        ..Default::default()
    };
    cfg.api.keys = vec![KEY.to_string()];
    cfg.sweep.settle_s = 0.02;
    cfg.sim.time_scale = 50.0;
    cfg.motor.port = "sim".into();
    cfg
}

struct Api {
    base: String,
    http: reqwest::Client,
}

impl Api {
    fn new(addr: std::net::SocketAddr) -> Api {
        Api {
            base: format!("http://{addr}"),
            http: reqwest::Client::builder()
                .timeout(Duration::from_secs(120))
                .build()
                .unwrap(),
        }
    }
    fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }
    async fn get(&self, path: &str) -> reqwest::Response {
        self.http.get(self.url(path)).send().await.unwrap()
    }
    async fn get_json(&self, path: &str) -> Value {
        let r = self.get(path).await;
        assert_eq!(r.status(), StatusCode::OK, "GET {path}");
        r.json().await.unwrap()
    }
    async fn post(&self, path: &str, body: Value) -> reqwest::Response {
        self.http
            .post(self.url(path))
            .bearer_auth(KEY)
            .json(&body)
            .send()
            .await
            .unwrap()
    }
    async fn post_ok(&self, path: &str, body: Value) -> Value {
        let r = self.post(path, body).await;
        let status = r.status();
        let v: Value = r.json().await.unwrap();
        assert!(status.is_success(), "POST {path}: {status} {v}");
        v
    }
    /// Polls `path` until `done(json)` holds (bounded).
    async fn wait_for(&self, path: &str, secs: u64, done: impl Fn(&Value) -> bool) -> Value {
        timeout(Duration::from_secs(secs), async {
            loop {
                let v = self.get_json(path).await;
                if done(&v) {
                    return v;
                }
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        })
        .await
        .unwrap_or_else(|_| panic!("{path} did not reach the expected state within {secs} s"))
    }
}

async fn start(dir: &Path) -> (RunningServer, Api) {
    let srv = timeout(Duration::from_secs(60), server::start(test_config(dir)))
        .await
        .expect("server starts")
        .unwrap();
    let api = Api::new(srv.addr);
    (srv, api)
}

/// A GSF file of synthetic Gaussian profiles of the simulated surface (heights in metres).
pub(crate) fn synthetic_gsf(seed: u64) -> Vec<u8> {
    let (lines, points, length) = (256, 2048, 64.0);
    let rows = synth::gaussian_profiles(SIGMA_UM, T_UM, lines, points, length, seed);
    let ch = Channel {
        name: "Height".into(),
        unit: "m".into(),
        nx: points,
        ny: lines,
        size_x: length * 1e-6,
        size_y: lines as f64 * length / points as f64 * 1e-6,
        xy_unit: "m".into(),
        data: rows.iter().flatten().map(|h| h * 1e-6).collect(),
    };
    let mut out = Vec::new();
    afm::gsf::write(&mut out, &ch).unwrap();
    out
}

fn afm_data(name: &str) -> Vec<u8> {
    std::fs::read(
        PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("tests/data/afm")
            .join(name),
    )
    .unwrap()
}

async fn create_sample(api: &Api, name: &str) -> i64 {
    let v = api
        .post_ok("/api/v1/samples", json!({"name": name, "material": "Al"}))
        .await;
    v["id"].as_i64().unwrap()
}

async fn upload(api: &Api, sample: i64, files: Vec<(&str, Vec<u8>)>) -> reqwest::Response {
    let mut form = Form::new().text("azimuth_deg", "0").text("batch", "b1");
    for (name, bytes) in files {
        form = form.part("file", Part::bytes(bytes).file_name(name.to_string()));
    }
    api.http
        .post(api.url(&format!("/api/v1/samples/{sample}/afm")))
        .header("x-api-key", KEY)
        .multipart(form)
        .send()
        .await
        .unwrap()
}

/// Angles around specular (θl = −24.6°) where the simulated surface reflects.
fn sweep_angles() -> Vec<f64> {
    vec![
        -44.6, -39.6, -34.6, -31.6, -29.6, -27.6, -26.6, -25.6, -24.6, -23.6, -22.6, -21.6, -19.6,
        -17.6, -14.6, -9.6, -4.6,
    ]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sample_upload_sweep_predict_plot_and_calibrate_over_http() {
    let dir = tempfile::tempdir().unwrap();
    let (srv, api) = start(dir.path()).await;
    assert_eq!(api.get_json("/healthz").await["status"], "ok");

    let sample = create_sample(&api, "Al-synthetic").await;
    // A real instrument file as well as the synthetic surface, in separate samples.
    let other = create_sample(&api, "di-3").await;
    let r = upload(&api, other, vec![("di-3.di", afm_data("di-3.di"))]).await;
    assert_eq!(r.status(), StatusCode::CREATED);
    let b: Value = r.json().await.unwrap();
    // di-3.di holds ZSensor, AmplitudeError, Height…: the default is the topography by name.
    assert_eq!(b["files"][0]["channel"], "Height", "{b}");
    assert_eq!(
        b["files"][0]["lines"].as_i64().unwrap()
            + b["stats"]["rejected"]
                .as_array()
                .map_or(0, |r| r.iter().map(|x| x["lines"].as_i64().unwrap()).sum()),
        256
    );

    let r = upload(
        &api,
        sample,
        vec![
            ("surface-a.gsf", synthetic_gsf(11)),
            ("surface-b.gsf", synthetic_gsf(12)),
        ],
    )
    .await;
    assert_eq!(r.status(), StatusCode::CREATED);
    let batch: Value = r.json().await.unwrap();
    assert_eq!(batch["files"].as_array().unwrap().len(), 2);
    let rms = batch["stats"]["rms_height_um"].as_f64().unwrap();
    assert!(
        (rms - SIGMA_UM).abs() < 0.2 * SIGMA_UM,
        "batch rms {rms} vs synthetic σ {SIGMA_UM}"
    );

    // Sweep on the emulated stage and simulated camera.
    let angles = sweep_angles();
    let created = api
        .post_ok(
            "/api/v1/sweeps",
            json!({"sample_id": sample, "plan": {"theta_l_deg": angles, "settle_s": 0.02}}),
        )
        .await;
    let sweep = created["sweep"]["id"].as_i64().unwrap();
    assert_eq!(created["sweep"]["total_steps"], angles.len());
    let done = api
        .wait_for(&format!("/api/v1/sweeps/{sweep}"), 300, |v| {
            v["state"] != "queued" && v["state"] != "running"
        })
        .await;
    assert_eq!(done["state"], "completed", "{done}");
    assert_eq!(done["job"]["state"], "succeeded");
    assert_eq!(done["job"]["progress"]["fraction"], 1.0);
    let points = api
        .get_json(&format!("/api/v1/sweeps/{sweep}/points"))
        .await;
    let points = points["items"].as_array().unwrap();
    assert_eq!(points.len(), angles.len());
    for (p, a) in points.iter().zip(&angles) {
        assert!(
            (p["position_deg"].as_f64().unwrap() - a).abs() < 0.02,
            "stage reached {a}: {p}"
        );
        assert!(p["flux"].as_f64().unwrap() > 0.0);
        for f in p["frame_paths"].as_array().unwrap() {
            assert!(
                dir.path().join(f.as_str().unwrap()).is_file(),
                "raw frame kept: {f}"
            );
        }
    }
    // The measured curve follows the simulated surface's Φ (Eq. 4.6 by the Beckmann series)
    // up to one scale: stage angles, camera, HDR and storage keep the shape.
    let al = gonio::physics::material::lookup("Al")
        .unwrap()
        .index_at(0.5)
        .unwrap();
    let theta_v = 24.6f64.to_radians();
    let truth: Vec<f64> = angles
        .iter()
        .map(|a| {
            gonio::physics::truth::beckmann_flux(
                SIGMA_UM,
                T_UM,
                theta_v,
                a.to_radians(),
                0.5,
                al,
                0.0,
            )
        })
        .collect();
    let flux: Vec<f64> = points.iter().map(|p| p["flux"].as_f64().unwrap()).collect();
    let scale = flux.iter().zip(&truth).map(|(m, t)| m * t).sum::<f64>()
        / truth.iter().map(|t| t * t).sum::<f64>();
    let peak = flux.iter().copied().fold(0.0, f64::max);
    let rms = (flux
        .iter()
        .zip(&truth)
        .map(|(m, t)| (m - scale * t).powi(2))
        .sum::<f64>()
        / flux.len() as f64)
        .sqrt();
    assert!(
        rms / peak < 0.05,
        "measured vs Beckmann truth: NRMSE {} (flux {flux:?}, truth {truth:?})",
        rms / peak
    );

    // Prediction from the uploaded profiles at the same angles.
    let pred = api
        .post_ok(
            "/api/v1/predictions",
            json!({"sample_id": sample, "theta_l_deg": angles, "azimuths_deg": [0.0]}),
        )
        .await;
    let pid = pred["prediction"]["id"].as_i64().unwrap();
    let p = api
        .wait_for(&format!("/api/v1/predictions/{pid}"), 300, |v| {
            v["state"] != "pending"
        })
        .await;
    assert_eq!(p["state"], "done", "{p}");
    assert_eq!(
        p["result"]["theta_l_deg"].as_array().unwrap().len(),
        angles.len()
    );
    let csv = api
        .get(&format!("/api/v1/predictions/{pid}?format=csv"))
        .await
        .text()
        .await
        .unwrap();
    let mut lines = csv.lines();
    assert!(lines.next().unwrap().starts_with("theta_l_deg"), "{csv}");
    assert_eq!(lines.count(), angles.len());
    let csv_c = api
        .get(&format!(
            "/api/v1/predictions/{pid}?format=csv&components=true"
        ))
        .await
        .text()
        .await
        .unwrap();
    assert!(csv_c.lines().next().unwrap().contains("diffuse"), "{csv_c}");

    // Calibrate on this sample: G by least squares; the prediction from AFM profiles alone must
    // follow what the simulated camera measured through the HDR pipeline.
    let cal = api
        .post_ok(
            "/api/v1/calibrations",
            json!({"sweep_id": sweep, "prediction_id": pid}),
        )
        .await;
    let g = cal["g"].as_f64().unwrap();
    let nrmse = cal["nrmse"].as_f64().unwrap();
    let peak_err = cal["peak_ratio_error"].as_f64().unwrap();
    assert!(g > 0.0);
    eprintln!("whole chain: NRMSE {nrmse}, peak ratio error {peak_err}");
    // The whole chain (AFM file → MACF prediction vs. camera → HDR → G) must hold the same 5 %
    // as the sweep against the analytic truth above: 512 lines of 64 um of a rough surface
    // (g ≈ 21, no coherent part) predict Φ to ~2 % NRMSE and ~1 % at the peak.
    assert!(nrmse < 0.05, "NRMSE {nrmse} ({cal})");
    assert!(peak_err.abs() < 0.05, "peak ratio error {peak_err} ({cal})");
    assert_eq!(cal["points"], angles.len());
    let got = api
        .get_json(&format!("/api/v1/calibrations/{}", cal["id"]))
        .await;
    assert_eq!(
        got["g"], cal["g"],
        "the stored calibration reads back: {got}"
    );
    let cmp = api
        .get_json(&format!("/api/v1/predictions/{pid}/compare"))
        .await;
    assert_eq!(cmp["calibration_id"], cal["id"]);
    assert!((cmp["nrmse"].as_f64().unwrap() - nrmse).abs() < 1e-12);
    let pred_peak = cmp["predicted"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .fold(0.0, f64::max);
    let meas_peak = cmp["measured"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .fold(0.0, f64::max);
    assert!(
        (pred_peak / meas_peak - 1.0 - peak_err).abs() < 1e-9,
        "compare reports in measured units"
    );

    // Plots, predicted vs measured.
    let svg = api.get(&format!("/api/v1/predictions/{pid}/plot")).await;
    assert_eq!(svg.headers()["content-type"], "image/svg+xml");
    let svg = svg.text().await.unwrap();
    assert!(svg.contains("measured, sweep") && svg.contains("predicted"));
    assert_eq!(
        svg.matches("<circle").count(),
        angles.len() + 1,
        "one marker per measured angle and one in the legend"
    );
    let png = api
        .get(&format!("/api/v1/predictions/{pid}/plot?format=png"))
        .await;
    assert_eq!(png.headers()["content-type"], "image/png");
    assert!(png.bytes().await.unwrap().starts_with(b"\x89PNG"));

    // Operations endpoints.
    let metrics = api.get("/metrics").await.text().await.unwrap();
    assert!(
        metrics.contains(&format!("gonio_sweep_points {}", angles.len())),
        "{metrics}"
    );
    assert!(metrics.contains("gonio_jobs{lane=\"compute\",state=\"succeeded\"} 1"));
    let docs = api.get_json("/api/openapi.json").await;
    assert!(docs["paths"]["/api/v1/sweeps"].is_object());
    assert_eq!(api.get("/api/docs/").await.status(), StatusCode::OK);
    let st = api.get_json("/api/v1/instrument").await;
    assert_eq!(st["homed"], true);
    assert!(
        (st["position_deg"].as_f64().unwrap() - -4.6).abs() < 0.02,
        "{st}"
    );
    // A bench move goes through the instrument lane and ends where asked.
    let mv = api
        .post_ok("/api/v1/instrument/move", json!({"position_deg": 12.5}))
        .await;
    let job = api
        .wait_for(&format!("/api/v1/jobs/{}", mv["id"]), 60, |j| {
            j["state"] != "queued" && j["state"] != "running"
        })
        .await;
    assert_eq!(job["state"], "succeeded", "{job}");
    let st = api.get_json("/api/v1/instrument").await;
    assert!(
        (st["position_deg"].as_f64().unwrap() - 12.5).abs() < 0.02,
        "{st}"
    );
    let r = api
        .post("/api/v1/instrument/move", json!({"position_deg": 120.0}))
        .await;
    assert_eq!(
        r.status(),
        StatusCode::UNPROCESSABLE_ENTITY,
        "outside the soft limits"
    );
    timeout(Duration::from_secs(90), srv.shutdown())
        .await
        .unwrap();
}

/// Every response says how long the server took (`Server-Timing: app;dur=<ms>`), which can
/// be no longer than the client waited for it, and `/metrics` has the request-duration
/// histogram: as many requests counted as responses, cumulative buckets, a sum no larger than
/// the client's own waits.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn responses_carry_their_server_time_and_metrics_have_its_histogram() {
    let dir = tempfile::tempdir().unwrap();
    let (srv, api) = start(dir.path()).await;
    let mut waited = 0.0;
    for (i, path) in [
        "/api/v1/jobs?limit=5",
        "/api/v1/instrument",
        "/api/v1/samples",
        "/api/v1/nowhere",
    ]
    .iter()
    .cycle()
    .take(20)
    .enumerate()
    {
        let t0 = std::time::Instant::now();
        let r = api.get(path).await;
        let status = r.status();
        let header = r.headers()["server-timing"].to_str().unwrap().to_string();
        let _ = r.bytes().await.unwrap();
        let client_ms = t0.elapsed().as_secs_f64() * 1e3;
        waited += client_ms;
        let dur: f64 = header
            .strip_prefix("app;dur=")
            .unwrap_or_else(|| panic!("request {i} {path}: Server-Timing {header:?}"))
            .parse()
            .unwrap();
        assert!(
            (0.0..=client_ms).contains(&dur),
            "{path} ({status}): server says {dur} ms, the client waited {client_ms} ms"
        );
    }
    let text = api.get("/metrics").await.text().await.unwrap();
    let value = |name: &str| -> f64 {
        text.lines()
            .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.parse().ok())
            .unwrap_or_else(|| panic!("{name} not in /metrics:\n{text}"))
    };
    let responses: f64 = ["2xx", "3xx", "4xx", "5xx"]
        .iter()
        .map(|c| value(&format!("gonio_http_responses_total{{class=\"{c}\"}}")))
        .sum();
    let count = value("gonio_http_request_duration_seconds_count");
    assert!(
        count >= 20.0 && count == responses,
        "count {count}, responses {responses}"
    );
    assert_eq!(
        value("gonio_http_request_duration_seconds_bucket{le=\"+Inf\"}"),
        count
    );
    let buckets: Vec<f64> = text
        .lines()
        .filter(|l| l.starts_with("gonio_http_request_duration_seconds_bucket"))
        .map(|l| l.rsplit(' ').next().unwrap().parse().unwrap())
        .collect();
    assert_eq!(buckets.len(), 12, "11 bounds and +Inf");
    assert!(
        buckets.windows(2).all(|w| w[0] <= w[1]),
        "cumulative: {buckets:?}"
    );
    let sum = value("gonio_http_request_duration_seconds_sum");
    assert!(
        sum > 0.0 && sum * 1e3 <= waited,
        "sum {sum} s, the client waited {waited} ms"
    );
    timeout(Duration::from_secs(30), srv.shutdown())
        .await
        .expect("server stops");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cors_answers_only_the_configured_origins() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = test_config(dir.path());
    cfg.api.cors_origins = vec!["http://lab-pc:3000".into()];
    let srv = timeout(Duration::from_secs(60), server::start(cfg))
        .await
        .expect("server starts")
        .unwrap();
    let http = reqwest::Client::new();
    let preflight = |origin: &'static str| {
        http.request(
            reqwest::Method::OPTIONS,
            format!("http://{}/api/v1/samples", srv.addr),
        )
        .header("Origin", origin)
        .header("Access-Control-Request-Method", "POST")
        .header(
            "Access-Control-Request-Headers",
            "authorization,content-type",
        )
        .send()
    };
    let allowed = timeout(Duration::from_secs(10), preflight("http://lab-pc:3000"))
        .await
        .unwrap()
        .unwrap();
    let h = allowed.headers();
    assert_eq!(h["access-control-allow-origin"], "http://lab-pc:3000");
    let methods = h["access-control-allow-methods"]
        .to_str()
        .unwrap()
        .to_string();
    assert!(methods.contains("POST"), "{methods}");
    let other = timeout(Duration::from_secs(10), preflight("http://elsewhere"))
        .await
        .unwrap()
        .unwrap();
    assert!(
        other.headers().get("access-control-allow-origin").is_none(),
        "an origin not in the list gets no CORS grant"
    );
    timeout(Duration::from_secs(30), srv.shutdown())
        .await
        .expect("server stops");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mutations_need_a_key_and_reads_are_open_by_default() {
    let dir = tempfile::tempdir().unwrap();
    let (srv, api) = start(dir.path()).await;
    let url = api.url("/api/v1/samples");
    let body = json!({"name": "x", "material": "Al"});
    let r = api.http.post(&url).json(&body).send().await.unwrap();
    assert_eq!(r.status(), StatusCode::UNAUTHORIZED);
    let err: Value = r.json().await.unwrap();
    assert_eq!(err["error"]["code"], "unauthorized");
    let r = api
        .http
        .post(&url)
        .bearer_auth("wrong-key-0000000")
        .json(&body)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::UNAUTHORIZED);
    for path in [
        "/api/v1/instrument/home",
        "/api/v1/instrument/stop",
        "/api/v1/jobs/1/cancel",
        "/api/v1/sweeps",
    ] {
        let r = api
            .http
            .post(api.url(path))
            .json(&json!({}))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::UNAUTHORIZED, "{path}");
    }
    let r = api
        .http
        .delete(api.url("/api/v1/samples/1"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::UNAUTHORIZED);
    assert_eq!(
        api.get_json("/api/v1/samples").await["items"],
        json!([]),
        "nothing was created"
    );
    let r = api
        .http
        .post(&url)
        .header("x-api-key", KEY)
        .json(&body)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::CREATED);
    // A user mistake gets a 4xx that says what to change.
    let r = api.post("/api/v1/samples", json!({"name": "y"})).await;
    assert!(r.status().is_client_error());
    let r = api
        .post("/api/v1/samples", json!({"name": "x", "material": "Al"}))
        .await;
    assert_eq!(r.status(), StatusCode::CONFLICT);
    let e: Value = r.json().await.unwrap();
    assert!(
        e["error"]["message"]
            .as_str()
            .unwrap()
            .contains("already exists"),
        "{e}"
    );
    timeout(Duration::from_secs(30), srv.shutdown())
        .await
        .unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bad_file_rejects_the_whole_upload_and_stores_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let (srv, api) = start(dir.path()).await;
    let sample = create_sample(&api, "s").await;
    let mut truncated = afm_data("x3p-2.x3p");
    truncated.truncate(truncated.len() / 3);
    let r = upload(
        &api,
        sample,
        vec![
            ("good.gsf", synthetic_gsf(1)),
            ("notes.txt", b"these are my lab notes, not a scan".to_vec()),
        ],
    )
    .await;
    assert_eq!(r.status(), StatusCode::UNPROCESSABLE_ENTITY);
    let e: Value = r.json().await.unwrap();
    let msg = e["error"]["message"].as_str().unwrap();
    assert!(
        msg.contains("notes.txt") && msg.contains("nothing stored"),
        "{msg}"
    );
    let r = upload(
        &api,
        sample,
        vec![("good.gsf", synthetic_gsf(1)), ("cut.x3p", truncated)],
    )
    .await;
    assert_eq!(r.status(), StatusCode::UNPROCESSABLE_ENTITY);
    let e: Value = r.json().await.unwrap();
    assert!(
        e["error"]["message"].as_str().unwrap().contains("cut.x3p"),
        "{e}"
    );
    let r = upload(&api, sample, vec![]).await;
    assert_eq!(r.status(), StatusCode::UNPROCESSABLE_ENTITY);
    assert_eq!(
        api.get_json(&format!("/api/v1/samples/{sample}/afm")).await["items"],
        json!([])
    );
    assert!(
        !dir.path().join("afm").exists() || walk_files(&dir.path().join("afm")) == 0,
        "no raw file kept"
    );
    // Too large: over the configured limit (64 MiB) is refused with 413. The server answers as
    // soon as it has read past the limit and may close before the client has sent the rest,
    // so the body goes out from its own task (its write error ignored) while the response is
    // read: what a real client that reads early responses sees.
    let status = timeout(Duration::from_secs(120), oversized_upload(srv.addr, sample))
        .await
        .expect("the 413 arrives in time");
    assert_eq!(status, 413);
    timeout(Duration::from_secs(30), srv.shutdown())
        .await
        .unwrap();
}

/// Sends a multipart upload of 65 MiB to a server whose limit is 64 MiB over a raw socket and
/// returns the status code of the response.
async fn oversized_upload(addr: std::net::SocketAddr, sample: i64) -> u16 {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let stream = tokio::net::TcpStream::connect(addr).await.unwrap();
    let (mut rd, mut wr) = stream.into_split();
    let boundary = "gonio-test-boundary";
    let head = format!(
        "--{boundary}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"big.txt\"\r\n\r\n"
    );
    let tail = format!("\r\n--{boundary}--\r\n");
    let payload = 65 * 1024 * 1024;
    let len = head.len() + payload + tail.len();
    let request = format!(
        "POST /api/v1/samples/{sample}/afm HTTP/1.1\r\nHost: {addr}\r\nX-Api-Key: {KEY}\r\n\
         Content-Type: multipart/form-data; boundary={boundary}\r\nContent-Length: {len}\r\n\
         Connection: close\r\n\r\n{head}"
    );
    let writer = tokio::spawn(async move {
        let chunk = vec![b'1'; 1024 * 1024];
        if wr.write_all(request.as_bytes()).await.is_err() {
            return;
        }
        for _ in 0..65 {
            if wr.write_all(&chunk).await.is_err() {
                return;
            }
        }
        let _ = wr.write_all(tail.as_bytes()).await;
    });
    let mut got = Vec::new();
    let mut buf = [0u8; 4096];
    while !got.windows(4).any(|w| w == b"\r\n\r\n") {
        match rd.read(&mut buf).await {
            Ok(0) | Err(_) => break,
            Ok(n) => got.extend_from_slice(&buf[..n]),
        }
    }
    writer.abort();
    let text = String::from_utf8_lossy(&got);
    text.split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or_else(|| panic!("no HTTP status line in {text:?}"))
}

fn walk_files(dir: &Path) -> usize {
    std::fs::read_dir(dir)
        .map(|rd| {
            rd.map(|e| {
                let p = e.unwrap().path();
                if p.is_dir() { walk_files(&p) } else { 1 }
            })
            .sum()
        })
        .unwrap_or(0)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dry_run_expands_the_plan_and_limit_violations_refuse_the_sweep() {
    let dir = tempfile::tempdir().unwrap();
    let (srv, api) = start(dir.path()).await;
    let sample = create_sample(&api, "s").await;
    let r = api
        .post(
            "/api/v1/sweeps?dry_run=true",
            json!({"sample_id": sample, "plan": {}}),
        )
        .await;
    assert_eq!(r.status(), StatusCode::OK);
    let dry: Value = r.json().await.unwrap();
    let steps = dry["steps"].as_array().unwrap();
    assert_eq!(
        steps.len(),
        41 + 74,
        "default plan: 41 fine + 74 coarse angles"
    );
    assert!(dry["violations"].as_array().unwrap().is_empty());
    assert!(dry["estimated_duration_s"].as_f64().unwrap() > steps.len() as f64 * 0.5);
    assert_eq!(
        api.get_json("/api/v1/sweeps").await["items"],
        json!([]),
        "a dry run stores nothing"
    );
    // Numbers that cannot describe a sweep are a 422 naming the field.
    let r = api
        .post(
            "/api/v1/sweeps",
            json!({"sample_id": sample, "plan": {"fine_step_deg": -1}}),
        )
        .await;
    assert_eq!(r.status(), StatusCode::UNPROCESSABLE_ENTITY);
    let e: Value = r.json().await.unwrap();
    assert!(
        e["error"]["message"]
            .as_str()
            .unwrap()
            .contains("fine_step_deg"),
        "{e}"
    );
    timeout(Duration::from_secs(30), srv.shutdown())
        .await
        .unwrap();

    // With a forbidden stage range configured, the dry run lists the violations and a real
    // submission is refused with 409 (each field is valid; the stage cannot do them) and the
    // same list.
    let mut cfg = test_config(dir.path());
    cfg.motor.driver.forbidden_deg = vec![(-30.0, -28.0)];
    let srv = timeout(Duration::from_secs(60), server::start(cfg))
        .await
        .unwrap()
        .unwrap();
    let api = Api::new(srv.addr);
    let plan = json!({"sample_id": sample, "plan": {"theta_l_deg": [-40.0, -29.0, -20.0]}});
    let dry: Value = api
        .post("/api/v1/sweeps?dry_run=true", plan.clone())
        .await
        .json()
        .await
        .unwrap();
    let v = dry["violations"].as_array().unwrap();
    // From home (0°) to −40° crosses the range; −29° lies in it; leaving it is not counted twice.
    assert_eq!(v.len(), 2, "{dry}");
    assert_eq!(
        (v[0]["step_index"].as_i64(), v[1]["step_index"].as_i64()),
        (Some(0), Some(1))
    );
    assert!(v[0]["message"].as_str().unwrap().contains("crosses"));
    assert!(v[1]["message"].as_str().unwrap().contains("inside"));
    let r = api.post("/api/v1/sweeps", plan).await;
    assert_eq!(r.status(), StatusCode::CONFLICT);
    let e: Value = r.json().await.unwrap();
    assert_eq!(e["error"]["code"], "conflict");
    assert_eq!(e["error"]["details"].as_array().unwrap().len(), 2);
    assert_eq!(api.get_json("/api/v1/sweeps").await["items"], json!([]));
    timeout(Duration::from_secs(30), srv.shutdown())
        .await
        .unwrap();
}

/// The real binary as a child process; killed when dropped so no test leaves it running.
struct ServeProcess {
    child: Child,
    addr: String,
}

impl Drop for ServeProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn spawn_binary(data_dir: &Path) -> ServeProcess {
    let mut child = Command::new(env!("CARGO_BIN_EXE_gonio"))
        .args(["serve", "--sim", "--listen", "127.0.0.1:0", "--data-dir"])
        .arg(data_dir)
        .env("GONIO_API__KEYS", format!("[\"{KEY}\"]"))
        .env("GONIO_SIM__TIME_SCALE", "50")
        .env("GONIO_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn gonio serve");
    let stdout = child.stdout.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if let Some(a) = line.strip_prefix("gonio listening on http://") {
                let _ = tx.send(a.to_string());
            }
        }
    });
    let addr = rx
        .recv_timeout(Duration::from_secs(60))
        .expect("the server prints where it listens");
    ServeProcess { child, addr }
}

fn api_for(c: &ServeProcess) -> Api {
    Api::new(c.addr.parse().unwrap())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigkill_mid_sweep_then_resume_loses_and_duplicates_no_point() {
    let dir = tempfile::tempdir().unwrap();
    let first = spawn_binary(dir.path());
    let api = api_for(&first);
    let sample = create_sample(&api, "crash").await;
    let angles: Vec<f64> = (0..24).map(|k| -60.0 + 2.0 * k as f64).collect();
    let created = api
        .post_ok(
            "/api/v1/sweeps",
            json!({"sample_id": sample, "plan": {"theta_l_deg": angles, "settle_s": 0.15}}),
        )
        .await;
    let sweep = created["sweep"]["id"].as_i64().unwrap();
    api.wait_for(&format!("/api/v1/sweeps/{sweep}"), 120, |v| {
        v["points_stored"].as_i64().unwrap() >= 4
    })
    .await;
    // SIGKILL: no chance to checkpoint anything.
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(first.child.id() as i32),
        nix::sys::signal::Signal::SIGKILL,
    )
    .unwrap();
    drop(first);

    let second = spawn_binary(dir.path());
    let api = api_for(&second);
    let before = api
        .get_json(&format!("/api/v1/sweeps/{sweep}/points"))
        .await;
    let before = before["items"].as_array().unwrap().clone();
    let n0 = before.len();
    assert!(
        n0 >= 4 && n0 < angles.len(),
        "killed mid-sweep with {n0} points"
    );
    let s = api.get_json(&format!("/api/v1/sweeps/{sweep}")).await;
    assert_eq!(s["state"], "interrupted", "{s}");
    assert_eq!(s["job"]["state"], "interrupted");
    let r = api
        .post(&format!("/api/v1/sweeps/{sweep}/resume"), json!({}))
        .await;
    assert_eq!(r.status(), StatusCode::ACCEPTED);
    let done = api
        .wait_for(&format!("/api/v1/sweeps/{sweep}"), 300, |v| {
            v["state"] == "completed" || v["state"] == "failed"
        })
        .await;
    assert_eq!(done["state"], "completed", "{done}");
    let after = api
        .get_json(&format!("/api/v1/sweeps/{sweep}/points"))
        .await;
    let after = after["items"].as_array().unwrap();
    let steps: Vec<i64> = after
        .iter()
        .map(|p| p["step_index"].as_i64().unwrap())
        .collect();
    assert_eq!(
        steps,
        (0..angles.len() as i64).collect::<Vec<_>>(),
        "every step once, none lost"
    );
    assert_eq!(
        &after[..n0],
        &before[..],
        "points stored before the kill are untouched"
    );
    for (p, a) in after.iter().zip(&angles) {
        assert!((p["theta_l_deg"].as_f64().unwrap() - a).abs() < 1e-9);
    }
    let hist = api
        .get_json(&format!("/api/v1/jobs/{}", done["job"]["id"]))
        .await;
    let states: Vec<&str> = hist["history"]
        .as_array()
        .unwrap()
        .iter()
        .map(|h| h["to_state"].as_str().unwrap())
        .collect();
    assert_eq!(
        states,
        [
            "queued",
            "running",
            "interrupted",
            "queued",
            "running",
            "succeeded"
        ]
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_checkpoints_the_running_sweep_and_exits() {
    let dir = tempfile::tempdir().unwrap();
    let mut first = spawn_binary(dir.path());
    let api = api_for(&first);
    let sample = create_sample(&api, "term").await;
    let angles: Vec<f64> = (0..24).map(|k| -60.0 + 2.0 * k as f64).collect();
    let created = api
        .post_ok(
            "/api/v1/sweeps",
            json!({"sample_id": sample, "plan": {"theta_l_deg": angles, "settle_s": 0.15}}),
        )
        .await;
    let sweep = created["sweep"]["id"].as_i64().unwrap();
    api.wait_for(&format!("/api/v1/sweeps/{sweep}"), 120, |v| {
        v["points_stored"].as_i64().unwrap() >= 2
    })
    .await;
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(first.child.id() as i32),
        nix::sys::signal::Signal::SIGTERM,
    )
    .unwrap();
    let status = timeout(Duration::from_secs(60), async {
        loop {
            if let Some(s) = first.child.try_wait().unwrap() {
                return s;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    })
    .await
    .expect("exits after SIGTERM");
    assert!(status.success(), "{status:?}");
    drop(first);
    let second = spawn_binary(dir.path());
    let api = api_for(&second);
    let s = api.get_json(&format!("/api/v1/sweeps/{sweep}")).await;
    assert_eq!(s["state"], "interrupted", "{s}");
    let n = s["points_stored"].as_i64().unwrap();
    assert!(n >= 2 && n < angles.len() as i64);
    let hist = api
        .get_json(&format!("/api/v1/jobs/{}", s["job"]["id"]))
        .await;
    let last = hist["history"].as_array().unwrap().last().unwrap().clone();
    assert_eq!(last["to_state"], "interrupted");
    assert!(
        last["message"].as_str().unwrap().contains("resumable"),
        "graceful, not recovered at start-up: {last}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn instrument_ports_lists_this_machine_and_is_documented() {
    let dir = tempfile::tempdir().unwrap();
    let (srv, api) = start(dir.path()).await;
    let r = api.get("/api/v1/instrument/ports").await;
    assert_eq!(r.status(), StatusCode::OK);
    // The test machine may have no serial port: whatever is listed exists and is marked
    // as a TDC001 exactly when its USB id is 0403:faf0.
    let ports: Vec<Value> = r.json().await.unwrap();
    for p in &ports {
        assert!(Path::new(p["port"].as_str().unwrap()).exists(), "{p}");
        assert_eq!(p["tdc001"], p["vid"] == "0403" && p["pid"] == "faf0", "{p}");
    }
    let docs = api.get_json("/api/openapi.json").await;
    let ok = &docs["paths"]["/api/v1/instrument/ports"]["get"]["responses"]["200"];
    let schema = &ok["content"]["application/json"]["schema"];
    assert_eq!(schema["type"], "array", "{ok}");
    assert_eq!(
        schema["items"]["$ref"], "#/components/schemas/SerialPort",
        "{ok}"
    );
    let props = &docs["components"]["schemas"]["SerialPort"]["properties"];
    for field in [
        "port",
        "kind",
        "vid",
        "pid",
        "serial_number",
        "manufacturer",
        "product",
        "tdc001",
    ] {
        assert!(
            props[field].is_object(),
            "SerialPort.{field} missing: {props}"
        );
    }
    timeout(Duration::from_secs(90), srv.shutdown())
        .await
        .unwrap();
}

/// One preparation path: `gonio predict` on a file and the service on the same file uploaded
/// give the same curve and the same standard errors. The file has a NaN row and a constant row,
/// which both must screen out (the CLI used to refuse the NaN instead).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cli_and_http_prepare_the_same_files_the_same_way() {
    let dir = tempfile::tempdir().unwrap();
    let (lines, points, length) = (64, 1024, 32.0);
    let mut rows = synth::gaussian_profiles(SIGMA_UM, T_UM, lines, points, length, 77);
    rows[5][100] = f64::NAN;
    rows[9].iter_mut().for_each(|z| *z = 0.1);
    let ch = Channel {
        name: "Height".into(),
        unit: "m".into(),
        nx: points,
        ny: lines,
        size_x: length * 1e-6,
        size_y: lines as f64 * length / points as f64 * 1e-6,
        xy_unit: "m".into(),
        data: rows.iter().flatten().map(|h| h * 1e-6).collect(),
    };
    let mut bytes = Vec::new();
    afm::gsf::write(&mut bytes, &ch).unwrap();
    let file = dir.path().join("scan.gsf");
    std::fs::write(&file, &bytes).unwrap();
    let angles = sweep_angles();
    let theta_l = format!("{}:{}:1", angles[0], angles[0] + 40.0);

    let out = Command::new(env!("CARGO_BIN_EXE_gonio"))
        .args(["predict", "--theta-l", &theta_l, "--material", "al"])
        .arg(&file)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let cli = String::from_utf8(out.stdout).unwrap();

    let (srv, api) = start(dir.path()).await;
    let sample = create_sample(&api, "prep").await;
    let r = upload(&api, sample, vec![("scan.gsf", bytes)]).await;
    assert_eq!(r.status(), StatusCode::CREATED);
    let b: Value = r.json().await.unwrap();
    assert_eq!(b["stats"]["lines"], 62, "{b}");
    let theta: Vec<f64> = (0..=40).map(|i| angles[0] + i as f64).collect();
    let pred = api
        .post_ok(
            "/api/v1/predictions",
            json!({"sample_id": sample, "theta_l_deg": theta, "azimuths_deg": [0.0], "theta_v_deg": 24.6, "wavelength_um": 0.5}),
        )
        .await;
    let pid = pred["prediction"]["id"].as_i64().unwrap();
    let p = api
        .wait_for(&format!("/api/v1/predictions/{pid}"), 300, |v| {
            v["state"] != "pending" && v["state"] != "running"
        })
        .await;
    assert_eq!(p["state"], "done", "{p}");
    let http = api
        .get(&format!("/api/v1/predictions/{pid}?format=csv"))
        .await
        .text()
        .await
        .unwrap();
    let parse = |t: &str| -> (String, Vec<Vec<f64>>) {
        let mut l = t.lines();
        let header = l.next().unwrap().to_string();
        (
            header,
            l.map(|r| r.split(',').map(|v| v.parse().unwrap()).collect())
                .collect(),
        )
    };
    let ((hc, rc), (hh, rh)) = (parse(&cli), parse(&http));
    assert_eq!(hc, "theta_l_deg,intensity,intensity_std");
    assert_eq!(hc, hh);
    assert_eq!(rc.len(), rh.len());
    for (a, b) in rc.iter().zip(&rh) {
        for (x, y) in a.iter().zip(b) {
            assert!(
                (x - y).abs() <= 1e-9 * x.abs().max(y.abs()) + 1e-300,
                "{a:?} vs {b:?}"
            );
        }
    }
    timeout(Duration::from_secs(30), srv.shutdown())
        .await
        .unwrap();
}

/// A 2D map as GSF bytes: an isotropic Gaussian surface (σ = 0.05 um, T = 0.6 um) of 128 × 96
/// points at 0.05 um, heights in m, with `holes` as missing (NaN) points.
fn map_gsf(seed: u64, holes: &[(usize, usize)]) -> Vec<u8> {
    let spec = synth::RandomSurface::isotropic(synth::Acf::Gaussian, 0.05, 0.6);
    let (nx, ny, d) = (128, 96, 0.05);
    let [mut z, _] = synth::random_surfaces(&spec, nx, ny, d, d, seed).unwrap();
    for &(i, j) in holes {
        z[j * nx + i] = f64::NAN;
    }
    let ch = Channel {
        name: "Height".into(),
        unit: "m".into(),
        nx,
        ny,
        size_x: nx as f64 * d * 1e-6,
        size_y: ny as f64 * d * 1e-6,
        xy_unit: "m".into(),
        data: z.iter().map(|h| h * 1e-6).collect(),
    };
    let mut out = Vec::new();
    afm::gsf::write(&mut out, &ch).unwrap();
    out
}

/// The GSF bytes read by the map reader of `gonio kirchhoff2d` (the CLI's path).
fn read_map(name: &str, bytes: &[u8]) -> gonio::physics::Heightfield {
    let scan = afm::read_bytes(name, bytes).unwrap();
    afm::map::heightfield(scan.height_channel(None).unwrap(), name).unwrap()
}

async fn upload_at(api: &Api, sample: i64, azimuth: &str, name: &str, bytes: Vec<u8>) -> i64 {
    let form = Form::new()
        .text("azimuth_deg", azimuth.to_string())
        .part("file", Part::bytes(bytes).file_name(name.to_string()));
    let r = api
        .http
        .post(api.url(&format!("/api/v1/samples/{sample}/afm")))
        .header("x-api-key", KEY)
        .multipart(form)
        .send()
        .await
        .unwrap();
    let status = r.status();
    let v: Value = r.json().await.unwrap();
    assert_eq!(status, StatusCode::CREATED, "{v}");
    v["id"].as_i64().unwrap()
}

/// `"method": "kirchhoff2d"` on uploaded 2D maps: the job's curves (intensity, diffuse,
/// coherent, and the spread across windows as intensity_std) equal `physics::kirchhoff2d` run
/// directly on the same file read by the CLI's map reader, to 1e-12 relative; a map scanned at
/// azimuth α predicts at sample azimuth α what the library gives along its x axis; a masked
/// window is left out and reported. Every refusal names its field or file and queues nothing.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn kirchhoff2d_on_uploaded_maps_equals_the_library_and_refuses_what_it_cannot_use() {
    use gonio::physics::kirchhoff2d::{Kirchhoff2dOptions, kirchhoff2d};
    use gonio::physics::{Method, PredictRequest};
    let dir = tempfile::tempdir().unwrap();
    let (srv, api) = start(dir.path()).await;
    let sample = create_sample(&api, "map").await;
    // One missing point inside the window at (32..64, 0..32) of 1.6-um (32-point) windows.
    let bytes = map_gsf(71, &[(40, 7)]);
    let b0 = upload_at(&api, sample, "0", "map.gsf", bytes.clone()).await;
    let b30 = upload_at(&api, sample, "30", "map.gsf", bytes.clone()).await;
    let theta_l: Vec<f64> = (0..16).map(|i| -44.0 + 2.5 * i as f64).collect();
    let body = |batches: &[i64], azimuths: &[f64], physics: Value| {
        json!({"sample_id": sample, "batch_ids": batches, "theta_v_deg": 24.6,
               "theta_l_deg": theta_l, "index": "0.8126+6.0481i", "wavelength_um": 0.5,
               "azimuths_deg": azimuths, "physics": physics})
    };
    let physics =
        json!({"method": "kirchhoff2d", "kirchhoff2d": {"window_um": 1.6, "smoothing_cells": 1.5}});
    let run = |batches: Vec<i64>, azimuths: Vec<f64>| {
        let (api, body, physics) = (&api, &body, physics.clone());
        async move {
            let v = api
                .post_ok("/api/v1/predictions", body(&batches, &azimuths, physics))
                .await;
            assert_eq!(v["prediction"]["method"], "kirchhoff2d", "{v}");
            let pid = v["prediction"]["id"].as_i64().unwrap();
            let p = api
                .wait_for(&format!("/api/v1/predictions/{pid}"), 300, |v| {
                    v["state"] != "pending"
                })
                .await;
            assert_eq!(p["state"], "done", "{p}");
            (pid, p)
        }
    };

    // The library on the same bytes, through the CLI's reader.
    let map = read_map("map.gsf", &bytes);
    assert_eq!(map.missing_count(), 1);
    let lib = |azimuths: &[f64]| {
        let req = PredictRequest {
            method: Method::Kirchhoff2d,
            theta_v: 24.6f64.to_radians(),
            theta_l: theta_l.iter().map(|t| t.to_radians()).collect(),
            wavelength: 0.5,
            index: num_complex::Complex64::new(0.8126, 6.0481),
            azimuths: azimuths.iter().map(|a| a.to_radians()).collect(),
            interpolation: Default::default(),
            accuracy: Default::default(),
            microfacet: Default::default(),
        };
        let opt = Kirchhoff2dOptions {
            window_um: Some(1.6),
            smoothing_cells: 1.5,
            remove_plane: true,
        };
        kirchhoff2d(std::slice::from_ref(&map), &req, &opt).unwrap()
    };
    let same = |got: &Value, want: &[f64], what: &str| {
        let got: Vec<f64> = got
            .as_array()
            .unwrap_or_else(|| panic!("{what} missing"))
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert_eq!(got.len(), want.len(), "{what}");
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!(
                (g - w).abs() <= 1e-12 * w.abs().max(1e-300),
                "{what}[{i}]: API {g} vs library {w}"
            );
        }
    };
    let (pid, p) = run(vec![b0], vec![0.0, 30.0]).await;
    let want = lib(&[0.0, 30.0]);
    assert_eq!(want.report.windows, 11, "12 windows of 32 × 32, one masked");
    let res = &p["result"];
    same(
        &res["theta_l_deg"],
        &want
            .theta_l
            .iter()
            .map(|t| t.to_degrees())
            .collect::<Vec<_>>(),
        "theta_l_deg",
    );
    for (c, w) in res["curves"].as_array().unwrap().iter().zip(&want.curves) {
        assert!((c["azimuth_deg"].as_f64().unwrap() - w.azimuth.to_degrees()).abs() < 1e-9);
        same(&c["intensity"], &w.intensity, "intensity");
        same(&c["diffuse"], &w.diffuse, "diffuse");
        same(&c["coherent"], &w.coherent, "coherent");
        same(
            &c["intensity_std"],
            w.intensity_std.as_ref().unwrap(),
            "intensity_std",
        );
    }
    // The report: windows used and masked, how missing points were handled, what was read.
    let r = &p["report"];
    assert_eq!(r["method"], "kirchhoff2d", "{r}");
    assert_eq!(r["windows"], 11, "{r}");
    assert_eq!(r["window_points"], json!([32, 32]), "{r}");
    assert_eq!(r["maps"][0]["windows_masked"], 1, "{r}");
    assert_eq!(r["maps"][0]["missing"]["count"], 1, "{r}");
    assert!(
        r["missing_points"].as_str().unwrap().contains("left out"),
        "{r}"
    );
    assert_eq!(r["files"][0]["file"], "map.gsf", "{r}");
    assert_eq!(r["files"][0]["batch_id"], b0, "{r}");
    // The CSV has the CLI's columns: intensity and its standard error per azimuth.
    let csv = api
        .get(&format!("/api/v1/predictions/{pid}?format=csv"))
        .await
        .text()
        .await
        .unwrap();
    let mut out = Vec::new();
    want.write_csv(&mut out, false, &["0".to_string(), "30".to_string()])
        .unwrap();
    assert_eq!(csv, String::from_utf8(out).unwrap());

    // Scanned at α = 30°: sample azimuth 30° is the map's x axis.
    let (_, p30) = run(vec![b30], vec![30.0]).await;
    let want0 = lib(&[0.0]);
    let c = &p30["result"]["curves"][0];
    assert!(
        (c["azimuth_deg"].as_f64().unwrap() - 30.0).abs() < 1e-9,
        "{c}"
    );
    same(
        &c["intensity"],
        &want0.curves[0].intensity,
        "intensity at α",
    );
    assert_eq!(p30["report"]["map_azimuth_deg"], 30.0);

    // Refusals: the status, the field or file named, nothing queued.
    let line = {
        // One line of 256 points: a line scan, not a map.
        let rows = synth::gaussian_profiles(0.05, 0.6, 1, 256, 12.8, 3);
        let ch = Channel {
            name: "Height".into(),
            unit: "m".into(),
            nx: 256,
            ny: 1,
            size_x: 12.8e-6,
            size_y: 0.05e-6,
            xy_unit: "m".into(),
            data: rows[0].iter().map(|h| h * 1e-6).collect(),
        };
        let mut out = Vec::new();
        afm::gsf::write(&mut out, &ch).unwrap();
        out
    };
    let line_batch = upload_at(&api, sample, "0", "line.gsf", line).await;
    // A missing point in every 32 × 32 window.
    let holes: Vec<(usize, usize)> = (0..3)
        .flat_map(|b| (0..4).map(move |a| (a * 32 + 5, b * 32 + 9)))
        .collect();
    let holed = upload_at(&api, sample, "0", "holed.gsf", map_gsf(72, &holes)).await;
    let jobs = || async {
        api.get_json("/api/v1/jobs?limit=500").await["items"]
            .as_array()
            .unwrap()
            .len()
    };
    let before = jobs().await;
    let k2 = |knobs: Value| json!({"method": "kirchhoff2d", "kirchhoff2d": knobs});
    for (batches, physics, status, names) in [
        (
            vec![b0],
            json!({"method": "macf", "kirchhoff2d": {"window_um": 1.6}}),
            409,
            "physics.kirchhoff2d: applies to \"method\": \"kirchhoff2d\" only",
        ),
        (
            vec![b0],
            k2(json!({"window_um": -1.0})),
            422,
            "physics.kirchhoff2d.window_um",
        ),
        (
            vec![b0],
            k2(json!({"smoothing_cells": 17.0})),
            422,
            "physics.kirchhoff2d.smoothing_cells",
        ),
        (
            vec![b0],
            k2(json!({"window_um": 100.0})),
            409,
            "physics.kirchhoff2d.window_um",
        ),
        (vec![b0], k2(json!({"windows": 4})), 422, "windows"),
        (
            vec![b0],
            json!({"method": "kirchhoff2d", "accuracy": {"padding": 4}}),
            409,
            "physics.accuracy",
        ),
        (
            vec![b0],
            json!({"method": "kirchhoff2d", "microfacet": {"n_hz": 4}}),
            409,
            "physics.microfacet",
        ),
        (vec![b0, b30], k2(json!({"window_um": 1.6})), 409, "azimuth"),
        (
            vec![line_batch],
            k2(json!({})),
            409,
            "line.gsf: a line scan",
        ),
        (vec![holed], k2(json!({"window_um": 1.6})), 409, "holed.gsf"),
    ] {
        let r = api
            .post(
                "/api/v1/predictions",
                body(&batches, &[0.0], physics.clone()),
            )
            .await;
        let got = r.status().as_u16();
        let v: Value = r.json().await.unwrap();
        let msg = v["error"]["message"]
            .as_str()
            .unwrap_or_default()
            .to_string();
        assert_eq!(got, status, "{physics}: {v}");
        assert!(msg.contains(names), "{physics}: {msg}");
    }
    let e = api
        .post(
            "/api/v1/predictions",
            body(&[holed], &[0.0], k2(json!({"window_um": 1.6}))),
        )
        .await
        .json::<Value>()
        .await
        .unwrap();
    assert!(
        e["error"]["message"]
            .as_str()
            .unwrap()
            .contains("12 missing point(s)"),
        "{e}"
    );
    assert_eq!(jobs().await, before, "a refused prediction queues nothing");
    timeout(Duration::from_secs(30), srv.shutdown())
        .await
        .unwrap();
}
