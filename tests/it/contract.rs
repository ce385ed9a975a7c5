//! The HTTP contract at handler level: `api::router(state)` driven without a socket
//! (`tower::ServiceExt::oneshot`), one table row per (operation, status) the OpenAPI document
//! says the operation can answer. Each row's request is sent in order (later rows rely on the
//! state earlier ones made) and must get exactly that status; every error is the one JSON
//! shape; every 201/202 carries a `Location` that answers 200. The table is then checked
//! against the document itself: every documented (operation, status) has a row, or is in
//! [`PROVOKED_ELSEWHERE`] with the test that provokes it, so a status added to the document
//! without a way to reach it fails here.

use super::server::{KEY, synthetic_gsf, test_config};
use axum::body::Body;
use axum::http::{Method, Request, header};
use gonio::api::server;
use serde_json::{Value, json};
use std::collections::BTreeSet;
use std::time::Duration;
use tokio::time::timeout;
use tower::ServiceExt;

/// Documented statuses no row provokes through the router, with where they are provoked or
/// why they cannot be here.
const PROVOKED_ELSEWHERE: &[(&str, &str, &str)] = &[
    (
        "events_stream",
        "200",
        "a stream that does not end, which this table's whole-body reads cannot take: dashboard::the_event_stream_announces_a_home_over_http",
    ),
    (
        "calibration_get",
        "200",
        "needs a calibration of a finished sweep: sample_upload_sweep_predict_plot_and_calibrate_over_http",
    ),
    (
        "afm_upload",
        "429",
        "the key check answers it alike for every guarded operation after repeated failures from one address: faults::a_lan_facing_daemon_asks_for_the_key_on_reads_and_limits_failed_attempts, api::auth tests",
    ),
    (
        "calibrations_create",
        "429",
        "the key check answers it alike for every guarded operation after repeated failures from one address: faults::a_lan_facing_daemon_asks_for_the_key_on_reads_and_limits_failed_attempts, api::auth tests",
    ),
    (
        "instrument_home",
        "429",
        "the key check answers it alike for every guarded operation after repeated failures from one address: faults::a_lan_facing_daemon_asks_for_the_key_on_reads_and_limits_failed_attempts, api::auth tests",
    ),
    (
        "instrument_move",
        "429",
        "the key check answers it alike for every guarded operation after repeated failures from one address: faults::a_lan_facing_daemon_asks_for_the_key_on_reads_and_limits_failed_attempts, api::auth tests",
    ),
    (
        "instrument_stop",
        "429",
        "the key check answers it alike for every guarded operation after repeated failures from one address: faults::a_lan_facing_daemon_asks_for_the_key_on_reads_and_limits_failed_attempts, api::auth tests",
    ),
    (
        "job_cancel",
        "429",
        "the key check answers it alike for every guarded operation after repeated failures from one address: faults::a_lan_facing_daemon_asks_for_the_key_on_reads_and_limits_failed_attempts, api::auth tests",
    ),
    (
        "job_reorder",
        "429",
        "the key check answers it alike for every guarded operation after repeated failures from one address: faults::a_lan_facing_daemon_asks_for_the_key_on_reads_and_limits_failed_attempts, api::auth tests",
    ),
    (
        "predictions_create",
        "429",
        "the key check answers it alike for every guarded operation after repeated failures from one address: faults::a_lan_facing_daemon_asks_for_the_key_on_reads_and_limits_failed_attempts, api::auth tests",
    ),
    (
        "sample_delete",
        "429",
        "the key check answers it alike for every guarded operation after repeated failures from one address: faults::a_lan_facing_daemon_asks_for_the_key_on_reads_and_limits_failed_attempts, api::auth tests",
    ),
    (
        "sample_update",
        "429",
        "the key check answers it alike for every guarded operation after repeated failures from one address: faults::a_lan_facing_daemon_asks_for_the_key_on_reads_and_limits_failed_attempts, api::auth tests",
    ),
    (
        "samples_create",
        "429",
        "the key check answers it alike for every guarded operation after repeated failures from one address: faults::a_lan_facing_daemon_asks_for_the_key_on_reads_and_limits_failed_attempts, api::auth tests",
    ),
    (
        "sweep_abort",
        "429",
        "the key check answers it alike for every guarded operation after repeated failures from one address: faults::a_lan_facing_daemon_asks_for_the_key_on_reads_and_limits_failed_attempts, api::auth tests",
    ),
    (
        "sweep_cancel",
        "429",
        "the key check answers it alike for every guarded operation after repeated failures from one address: faults::a_lan_facing_daemon_asks_for_the_key_on_reads_and_limits_failed_attempts, api::auth tests",
    ),
    (
        "sweep_pause",
        "429",
        "the key check answers it alike for every guarded operation after repeated failures from one address: faults::a_lan_facing_daemon_asks_for_the_key_on_reads_and_limits_failed_attempts, api::auth tests",
    ),
    (
        "sweep_resume",
        "429",
        "the key check answers it alike for every guarded operation after repeated failures from one address: faults::a_lan_facing_daemon_asks_for_the_key_on_reads_and_limits_failed_attempts, api::auth tests",
    ),
    (
        "sweeps_create",
        "429",
        "the key check answers it alike for every guarded operation after repeated failures from one address: faults::a_lan_facing_daemon_asks_for_the_key_on_reads_and_limits_failed_attempts, api::auth tests",
    ),
    (
        "instrument_sim_fault",
        "409",
        "needs a daemon whose motor or camera is real: sweep::faults::tests::a_device_that_is_not_simulated_refuses_faults",
    ),
    (
        "instrument_sim_fault",
        "429",
        "the key check answers it alike for every guarded operation after repeated failures from one address: faults::a_lan_facing_daemon_asks_for_the_key_on_reads_and_limits_failed_attempts, api::auth tests",
    ),
    (
        "instrument_ports",
        "503",
        "needs a machine without sysfs; the handler maps that error (instrument_ports_lists_this_machine_and_is_documented)",
    ),
    (
        "healthz",
        "503",
        "needs the store to fail; not reachable from a request",
    ),
    (
        "calibrations_create",
        "201",
        "needs a finished sweep over the reflection lobe: sample_upload_sweep_predict_plot_and_calibrate_over_http",
    ),
    (
        "prediction_compare",
        "200",
        "needs a calibration: sample_upload_sweep_predict_plot_and_calibrate_over_http",
    ),
    (
        "afm_upload",
        "413",
        "a 65 MiB body: a_bad_file_rejects_the_whole_upload_and_stores_nothing (raw socket)",
    ),
];

enum Payload {
    None,
    Json(Value),
    Raw(&'static str, Vec<u8>),
}

struct Sent {
    status: u16,
    location: Option<String>,
    body: Value,
}

async fn send(app: &axum::Router, method: Method, path: &str, key: bool, p: Payload) -> Sent {
    let mut req = Request::builder().method(method).uri(path);
    if key {
        req = req.header(header::AUTHORIZATION, format!("Bearer {KEY}"));
    }
    let req = match p {
        Payload::None => req.body(Body::empty()),
        Payload::Json(v) => req
            .header(header::CONTENT_TYPE, "application/json")
            .body(Body::from(v.to_string())),
        Payload::Raw(ct, bytes) => req.header(header::CONTENT_TYPE, ct).body(Body::from(bytes)),
    }
    .unwrap();
    let resp = timeout(Duration::from_secs(120), app.clone().oneshot(req))
        .await
        .expect("the handler answers")
        .unwrap();
    let status = resp.status().as_u16();
    let location = resp
        .headers()
        .get(header::LOCATION)
        .map(|v| v.to_str().unwrap().to_string());
    let ct = resp
        .headers()
        .get(header::CONTENT_TYPE)
        .map(|v| v.to_str().unwrap().to_string())
        .unwrap_or_default();
    let bytes = axum::body::to_bytes(resp.into_body(), 64 << 20)
        .await
        .unwrap();
    let body = if ct.starts_with("application/json") {
        serde_json::from_slice(&bytes).unwrap()
    } else {
        Value::String(String::from_utf8_lossy(&bytes).into_owned())
    };
    Sent {
        status,
        location,
        body,
    }
}

fn multipart(files: &[(&str, &[u8])], fields: &[(&str, &str)]) -> Payload {
    let b = "contract-boundary";
    let mut out = Vec::new();
    for (name, value) in fields {
        out.extend(
            format!("--{b}\r\nContent-Disposition: form-data; name=\"{name}\"\r\n\r\n{value}\r\n")
                .as_bytes(),
        );
    }
    for (fname, bytes) in files {
        out.extend(
            format!(
                "--{b}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"{fname}\"\r\n\r\n"
            )
            .as_bytes(),
        );
        out.extend_from_slice(bytes);
        out.extend(b"\r\n");
    }
    out.extend(format!("--{b}--\r\n").as_bytes());
    Payload::Raw("multipart/form-data; boundary=contract-boundary", out)
}

/// The runner: sends a row, checks its status, the error shape and `Location`, records it.
struct Table {
    app: axum::Router,
    seen: BTreeSet<(String, String)>,
    /// (operation, status) whose response the document says carries `Location`.
    located: BTreeSet<(String, String)>,
}

impl Table {
    async fn row(
        &mut self,
        op: &str,
        method: Method,
        path: &str,
        key: bool,
        p: Payload,
        want: u16,
    ) -> Value {
        let r = send(&self.app, method.clone(), path, key, p).await;
        assert_eq!(
            r.status, want,
            "{op}: {method} {path} answered {} {}",
            r.status, r.body
        );
        if want >= 400 {
            let e = &r.body["error"];
            assert!(
                e["code"].is_string() && e["message"].as_str().is_some_and(|m| !m.is_empty()),
                "{op} {want}: not the error shape: {}",
                r.body
            );
        }
        if self.located.contains(&(op.to_string(), want.to_string())) {
            let loc = r
                .location
                .clone()
                .unwrap_or_else(|| panic!("{op} {want} has no Location"));
            let got = send(&self.app, Method::GET, &loc, true, Payload::None).await;
            assert_eq!(
                got.status, 200,
                "{op}: Location {loc} answered {}",
                got.status
            );
        }
        self.seen.insert((op.to_string(), want.to_string()));
        r.body
    }

    /// Polls `path` until `done` holds (bounded).
    async fn wait(&self, path: &str, secs: u64, done: impl Fn(&Value) -> bool) -> Value {
        timeout(Duration::from_secs(secs), async {
            loop {
                let r = send(&self.app, Method::GET, path, true, Payload::None).await;
                if done(&r.body) {
                    return r.body;
                }
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        })
        .await
        .unwrap_or_else(|_| panic!("{path} did not get there in {secs} s"))
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_documented_status_of_every_operation_is_what_the_router_answers() {
    use Method as M;
    let dir = tempfile::tempdir().unwrap();
    let cfg = test_config(dir.path());
    let doc = gonio::api::openapi::document(&cfg);
    let srv = timeout(Duration::from_secs(60), server::start(cfg))
        .await
        .unwrap()
        .unwrap();
    // Every 201 and 202 says where the new resource, job or acted-on sweep is.
    let mut located = BTreeSet::new();
    for item in doc["paths"].as_object().unwrap().values() {
        for (m, op) in item.as_object().unwrap() {
            if !["get", "post", "patch", "delete"].contains(&m.as_str()) {
                continue;
            }
            let id = op["operationId"].as_str().unwrap();
            for s in ["201", "202"] {
                let Some(r) = op["responses"].get(s) else {
                    continue;
                };
                assert!(
                    r["headers"].get("Location").is_some(),
                    "{id} {s} documents no Location"
                );
                located.insert((id.to_string(), s.to_string()));
            }
        }
    }
    assert_eq!(located.len(), 11, "{located:?}");
    let mut t = Table {
        app: gonio::api::router(srv.state.clone()),
        seen: BTreeSet::new(),
        located,
    };
    let j = Payload::Json;
    let gsf = synthetic_gsf(3);

    // Samples.
    let s1 = t
        .row(
            "samples_create",
            M::POST,
            "/api/v1/samples",
            true,
            j(json!({"name": "c-al", "material": "al"})),
            201,
        )
        .await["id"]
        .as_i64()
        .unwrap();
    t.row(
        "samples_create",
        M::POST,
        "/api/v1/samples",
        false,
        j(json!({"name": "x", "material": "al"})),
        401,
    )
    .await;
    t.row(
        "samples_create",
        M::POST,
        "/api/v1/samples",
        true,
        j(json!({"name": "c-al", "material": "al"})),
        409,
    )
    .await;
    t.row(
        "samples_create",
        M::POST,
        "/api/v1/samples",
        true,
        j(json!({"name": "", "material": "al"})),
        422,
    )
    .await;
    t.row(
        "samples_create",
        M::POST,
        "/api/v1/samples",
        true,
        Payload::Raw("application/json", b"{\"name\":".to_vec()),
        400,
    )
    .await;
    let huge = "x".repeat(3 << 20);
    t.row(
        "samples_create",
        M::POST,
        "/api/v1/samples",
        true,
        j(json!({"name": "h", "material": "al", "notes": huge})),
        413,
    )
    .await;
    let s2 = t
        .row(
            "samples_create",
            M::POST,
            "/api/v1/samples",
            true,
            j(json!({"name": "c-empty", "material": "Al"})),
            201,
        )
        .await["id"]
        .as_i64()
        .unwrap();
    let s3 = t
        .row(
            "samples_create",
            M::POST,
            "/api/v1/samples",
            true,
            j(json!({"name": "c-free", "material": "unobtainium"})),
            201,
        )
        .await["id"]
        .as_i64()
        .unwrap();
    t.row(
        "samples_list",
        M::GET,
        "/api/v1/samples?limit=1",
        false,
        Payload::None,
        200,
    )
    .await;
    t.row(
        "samples_list",
        M::GET,
        "/api/v1/samples?limit=x",
        false,
        Payload::None,
        400,
    )
    .await;
    t.row(
        "samples_list",
        M::GET,
        "/api/v1/samples?limit=0",
        false,
        Payload::None,
        422,
    )
    .await;
    t.row(
        "sample_get",
        M::GET,
        &format!("/api/v1/samples/{s1}"),
        false,
        Payload::None,
        200,
    )
    .await;
    t.row(
        "sample_get",
        M::GET,
        "/api/v1/samples/x",
        false,
        Payload::None,
        400,
    )
    .await;
    t.row(
        "sample_get",
        M::GET,
        "/api/v1/samples/999999",
        false,
        Payload::None,
        404,
    )
    .await;
    let s1p = format!("/api/v1/samples/{s1}");
    t.row(
        "sample_update",
        M::PATCH,
        &s1p,
        true,
        j(json!({"notes": "polished"})),
        200,
    )
    .await;
    t.row(
        "sample_update",
        M::PATCH,
        &s1p,
        false,
        j(json!({"notes": "x"})),
        401,
    )
    .await;
    t.row(
        "sample_update",
        M::PATCH,
        "/api/v1/samples/x",
        true,
        j(json!({"notes": "x"})),
        400,
    )
    .await;
    t.row(
        "sample_update",
        M::PATCH,
        "/api/v1/samples/999999",
        true,
        j(json!({"notes": "x"})),
        404,
    )
    .await;
    t.row(
        "sample_update",
        M::PATCH,
        &s1p,
        true,
        j(json!({"name": "c-empty"})),
        409,
    )
    .await;
    t.row(
        "sample_update",
        M::PATCH,
        &s1p,
        true,
        j(json!({"name": ""})),
        422,
    )
    .await;
    t.row(
        "sample_update",
        M::PATCH,
        &s1p,
        true,
        j(json!({"notes": "x".repeat(3 << 20)})),
        413,
    )
    .await;

    // AFM.
    let up = |s: i64| format!("/api/v1/samples/{s}/afm");
    let b1 = t
        .row(
            "afm_upload",
            M::POST,
            &up(s1),
            true,
            multipart(&[("a.gsf", &gsf)], &[("azimuth_deg", "0")]),
            201,
        )
        .await["id"]
        .as_i64()
        .unwrap();
    t.row(
        "afm_upload",
        M::POST,
        &up(s3),
        true,
        multipart(&[("a.gsf", &gsf)], &[]),
        201,
    )
    .await;
    t.row(
        "afm_upload",
        M::POST,
        &up(s1),
        false,
        multipart(&[("a.gsf", &gsf)], &[]),
        401,
    )
    .await;
    t.row(
        "afm_upload",
        M::POST,
        "/api/v1/samples/999999/afm",
        true,
        multipart(&[("a.gsf", &gsf)], &[]),
        404,
    )
    .await;
    t.row(
        "afm_upload",
        M::POST,
        &up(s1),
        true,
        multipart(&[("n.txt", b"not a scan")], &[]),
        422,
    )
    .await;
    t.row(
        "afm_upload",
        M::POST,
        &up(s1),
        true,
        Payload::Raw(
            "multipart/form-data; boundary=zz",
            b"--zz\r\nbroken".to_vec(),
        ),
        400,
    )
    .await;
    t.row("afm_list", M::GET, &up(s1), false, Payload::None, 200)
        .await;
    t.row(
        "afm_list",
        M::GET,
        "/api/v1/samples/x/afm",
        false,
        Payload::None,
        400,
    )
    .await;
    t.row(
        "afm_list",
        M::GET,
        "/api/v1/samples/999999/afm",
        false,
        Payload::None,
        404,
    )
    .await;
    t.row(
        "afm_list",
        M::GET,
        &format!("{}?limit=501", up(s1)),
        false,
        Payload::None,
        422,
    )
    .await;
    t.row(
        "afm_get",
        M::GET,
        &format!("/api/v1/afm/{b1}"),
        false,
        Payload::None,
        200,
    )
    .await;
    t.row(
        "afm_get",
        M::GET,
        "/api/v1/afm/x",
        false,
        Payload::None,
        400,
    )
    .await;
    t.row(
        "afm_get",
        M::GET,
        "/api/v1/afm/999999",
        false,
        Payload::None,
        404,
    )
    .await;

    // Predictions.
    let pred = |s: i64| json!({"sample_id": s, "theta_l": {"from": -30, "to": -20, "step": 5}});
    let created = t
        .row(
            "predictions_create",
            M::POST,
            "/api/v1/predictions",
            true,
            j(pred(s1)),
            202,
        )
        .await;
    let p1 = created["prediction"]["id"].as_i64().unwrap();
    let p1_job = created["job"]["id"].as_i64().unwrap();
    t.row(
        "predictions_create",
        M::POST,
        "/api/v1/predictions",
        false,
        j(pred(s1)),
        401,
    )
    .await;
    t.row(
        "predictions_create",
        M::POST,
        "/api/v1/predictions",
        true,
        j(pred(999999)),
        404,
    )
    .await;
    // No AFM data; a free-text material with neither `material` nor `index`.
    t.row(
        "predictions_create",
        M::POST,
        "/api/v1/predictions",
        true,
        j(pred(s2)),
        409,
    )
    .await;
    t.row(
        "predictions_create",
        M::POST,
        "/api/v1/predictions",
        true,
        j(pred(s3)),
        409,
    )
    .await;
    t.row(
        "predictions_create",
        M::POST,
        "/api/v1/predictions",
        true,
        j(json!({"sample_id": s1, "material": "unobtainium"})),
        422,
    )
    .await;
    t.row(
        "predictions_create",
        M::POST,
        "/api/v1/predictions",
        true,
        j(json!({"sample_id": s1, "index": "1-2i"})),
        422,
    )
    .await;
    // Physics knobs: a bad one is refused before anything is queued and named by its path;
    // knobs valid one by one but not together (or not with the method) are the 409.
    for (physics, want, names) in [
        (
            json!({"accuracy": {"padding": 1.5}}),
            422,
            "physics.accuracy.padding",
        ),
        (json!({"accuracy": {"speed": 1}}), 422, "speed"),
        (json!({"accuracy": {"dx": "0.1"}}), 422, "dx"),
        (
            json!({"method": "microfacet", "microfacet": {"n_shape": 64, "n_slant": 256, "n_alpha": 36}}),
            409,
            "dictionary elements",
        ),
        (
            json!({"microfacet": {"n_hz": 4}}),
            409,
            "physics.microfacet",
        ),
    ] {
        let e = t
            .row(
                "predictions_create",
                M::POST,
                "/api/v1/predictions",
                true,
                j(json!({"sample_id": s1, "physics": physics})),
                want,
            )
            .await;
        let msg = e["error"]["message"].as_str().unwrap_or_default();
        assert!(msg.contains(names), "{physics}: {msg}");
    }
    t.row(
        "predictions_create",
        M::POST,
        "/api/v1/predictions",
        true,
        Payload::Raw("application/json", b"[".to_vec()),
        400,
    )
    .await;
    t.row(
        "predictions_create",
        M::POST,
        "/api/v1/predictions",
        true,
        j(json!({"sample_id": s1, "theta_l_deg": vec![0.0; 400_000]})),
        413,
    )
    .await;
    // The BRDF request: a polar angle below the horizon is named (422); directions and a grid
    // together are the 409.
    let e = t
        .row(
            "predictions_create",
            M::POST,
            "/api/v1/predictions",
            true,
            j(json!({"sample_id": s1, "brdf": {"grid": {"theta_v_deg": [0, 90]}}})),
            422,
        )
        .await;
    assert!(
        e["error"]["message"]
            .as_str()
            .unwrap_or_default()
            .contains("brdf.grid.theta_v_deg[1]"),
        "{e}"
    );
    t.row(
        "predictions_create",
        M::POST,
        "/api/v1/predictions",
        true,
        j(json!({"sample_id": s1, "brdf": {"directions": [[30, 0, 10, 0]], "grid": {}}})),
        409,
    )
    .await;
    t.row(
        "predictions_list",
        M::GET,
        &format!("/api/v1/predictions?sample_id={s1}.0&limit=2.0"),
        false,
        Payload::None,
        200,
    )
    .await;
    t.row(
        "predictions_list",
        M::GET,
        "/api/v1/predictions?sample_id=1.5",
        false,
        Payload::None,
        400,
    )
    .await;
    t.row(
        "predictions_list",
        M::GET,
        "/api/v1/predictions?limit=501",
        false,
        Payload::None,
        422,
    )
    .await;
    let pp = format!("/api/v1/predictions/{p1}");
    t.row(
        "prediction_get",
        M::GET,
        "/api/v1/predictions/x",
        false,
        Payload::None,
        400,
    )
    .await;
    t.row(
        "prediction_get",
        M::GET,
        "/api/v1/predictions/999999",
        false,
        Payload::None,
        404,
    )
    .await;
    let job = t
        .wait(&format!("/api/v1/jobs/{p1_job}"), 600, |v| {
            ["succeeded", "failed", "cancelled"].contains(&v["state"].as_str().unwrap_or(""))
        })
        .await;
    assert_eq!(job["state"], "succeeded", "{job}");
    t.row("prediction_get", M::GET, &pp, false, Payload::None, 200)
        .await;
    // A θl-curve prediction has no BRDF table.
    t.row(
        "prediction_get",
        M::GET,
        &format!("{pp}?format=npy"),
        false,
        Payload::None,
        409,
    )
    .await;
    t.row(
        "prediction_plot",
        M::GET,
        &format!("{pp}/plot"),
        false,
        Payload::None,
        200,
    )
    .await;
    t.row(
        "prediction_plot",
        M::GET,
        "/api/v1/predictions/x/plot",
        false,
        Payload::None,
        400,
    )
    .await;
    t.row(
        "prediction_plot",
        M::GET,
        "/api/v1/predictions/999999/plot",
        false,
        Payload::None,
        404,
    )
    .await;
    t.row(
        "prediction_compare",
        M::GET,
        "/api/v1/predictions/x/compare",
        false,
        Payload::None,
        400,
    )
    .await;
    t.row(
        "prediction_compare",
        M::GET,
        "/api/v1/predictions/999999/compare",
        false,
        Payload::None,
        404,
    )
    .await;
    // No sweep of the sample yet.
    t.row(
        "prediction_compare",
        M::GET,
        &format!("{pp}/compare"),
        false,
        Payload::None,
        409,
    )
    .await;
    // A big prediction is still computing: its CSV and plot are refused, then it is cancelled.
    let big: Vec<f64> = (0..10_000).map(|k| -80.0 + k as f64 * 0.016).collect();
    let az: Vec<f64> = (0..16).map(|k| k as f64 * 10.0).collect();
    let slow = t
        .row(
            "predictions_create",
            M::POST,
            "/api/v1/predictions",
            true,
            j(json!({"sample_id": s1, "theta_l_deg": big, "azimuths_deg": az})),
            202,
        )
        .await;
    let sp = format!("/api/v1/predictions/{}", slow["prediction"]["id"]);
    t.row(
        "prediction_get",
        M::GET,
        &format!("{sp}?format=csv"),
        false,
        Payload::None,
        409,
    )
    .await;
    t.row(
        "prediction_plot",
        M::GET,
        &format!("{sp}/plot"),
        false,
        Payload::None,
        409,
    )
    .await;
    t.row(
        "job_cancel",
        M::POST,
        &format!("/api/v1/jobs/{}/cancel", slow["job"]["id"]),
        true,
        Payload::None,
        200,
    )
    .await;
    // The cancel stops the computation itself (the MACF route asks between its stages and
    // replicates), so the job ends as cancelled long before the 160000 directions' prediction
    // would (minutes of both cores in this build), and the predictions below do not queue
    // behind a result nobody wants.
    let cancelled = t
        .wait(&format!("/api/v1/jobs/{}", slow["job"]["id"]), 120, |v| {
            ["succeeded", "failed", "cancelled"].contains(&v["state"].as_str().unwrap_or(""))
        })
        .await;
    assert_eq!(cancelled["state"], "cancelled", "{cancelled}");

    // Jobs.
    t.row(
        "jobs_list",
        M::GET,
        "/api/v1/jobs?state=succeeded&limit=1",
        false,
        Payload::None,
        200,
    )
    .await;
    t.row(
        "jobs_list",
        M::GET,
        "/api/v1/jobs?state=sleeping",
        false,
        Payload::None,
        400,
    )
    .await;
    t.row(
        "jobs_list",
        M::GET,
        "/api/v1/jobs?limit=0",
        false,
        Payload::None,
        422,
    )
    .await;
    t.row(
        "job_get",
        M::GET,
        &format!("/api/v1/jobs/{p1_job}"),
        false,
        Payload::None,
        200,
    )
    .await;
    t.row(
        "job_get",
        M::GET,
        "/api/v1/jobs/x",
        false,
        Payload::None,
        400,
    )
    .await;
    t.row(
        "job_get",
        M::GET,
        "/api/v1/jobs/999999",
        false,
        Payload::None,
        404,
    )
    .await;
    let jc = format!("/api/v1/jobs/{p1_job}/cancel");
    t.row("job_cancel", M::POST, &jc, false, Payload::None, 401)
        .await;
    t.row(
        "job_cancel",
        M::POST,
        "/api/v1/jobs/x/cancel",
        true,
        Payload::None,
        400,
    )
    .await;
    t.row(
        "job_cancel",
        M::POST,
        "/api/v1/jobs/999999/cancel",
        true,
        Payload::None,
        404,
    )
    .await;
    t.row("job_cancel", M::POST, &jc, true, Payload::None, 409)
        .await;

    // Sweeps: a long one (ten angles, 3 s settling each) holds the instrument lane so that the
    // next ones stay queued.
    let angles: Vec<f64> = (0..10).map(|k| -30.0 + k as f64).collect();
    let long = json!({"sample_id": s1, "plan": {"theta_l_deg": angles, "settle_s": 3}});
    let sc = t
        .row(
            "sweeps_create",
            M::POST,
            "/api/v1/sweeps",
            true,
            j(long),
            202,
        )
        .await;
    let w1 = sc["sweep"]["id"].as_i64().unwrap();
    let w1p = format!("/api/v1/sweeps/{w1}");
    t.wait(&w1p, 60, |v| v["state"] == "running").await;
    let queued = json!({"sample_id": s1, "plan": {"theta_l_deg": [-30.0]}});
    let sc2 = t
        .row(
            "sweeps_create",
            M::POST,
            "/api/v1/sweeps",
            true,
            j(queued.clone()),
            202,
        )
        .await;
    let w2 = sc2["sweep"]["id"].as_i64().unwrap();
    let w2_job = sc2["job"]["id"].as_i64().unwrap();
    t.row(
        "sweeps_create",
        M::POST,
        "/api/v1/sweeps?dry_run=true",
        true,
        j(queued.clone()),
        200,
    )
    .await;
    t.row(
        "sweeps_create",
        M::POST,
        "/api/v1/sweeps",
        false,
        j(queued.clone()),
        401,
    )
    .await;
    t.row(
        "sweeps_create",
        M::POST,
        "/api/v1/sweeps",
        true,
        j(json!({"sample_id": 999999})),
        404,
    )
    .await;
    t.row(
        "sweeps_create",
        M::POST,
        "/api/v1/sweeps?dry_run=maybe",
        true,
        j(queued.clone()),
        400,
    )
    .await;
    t.row(
        "sweeps_create",
        M::POST,
        "/api/v1/sweeps",
        true,
        j(json!({"sample_id": s1, "plan": {"settle_s": 601}})),
        422,
    )
    .await;
    // Each field valid, together no step: everything blocked.
    t.row(
        "sweeps_create",
        M::POST,
        "/api/v1/sweeps",
        true,
        j(json!({"sample_id": s1, "plan": {"theta_l_deg": [-30.0], "blocked_deg": [[-31, -29]]}})),
        409,
    )
    .await;
    t.row(
        "sweeps_create",
        M::POST,
        "/api/v1/sweeps",
        true,
        j(json!({"sample_id": s1, "plan": {"theta_l_deg": vec![0.0; 400_000]}})),
        413,
    )
    .await;
    t.row(
        "sweeps_list",
        M::GET,
        &format!("/api/v1/sweeps?sample_id={s1}&limit=1"),
        false,
        Payload::None,
        200,
    )
    .await;
    t.row(
        "sweeps_list",
        M::GET,
        "/api/v1/sweeps?sample_id=x",
        false,
        Payload::None,
        400,
    )
    .await;
    t.row(
        "sweeps_list",
        M::GET,
        "/api/v1/sweeps?limit=501",
        false,
        Payload::None,
        422,
    )
    .await;
    t.row("sweep_get", M::GET, &w1p, false, Payload::None, 200)
        .await;
    t.row(
        "sweep_get",
        M::GET,
        "/api/v1/sweeps/x",
        false,
        Payload::None,
        400,
    )
    .await;
    t.row(
        "sweep_get",
        M::GET,
        "/api/v1/sweeps/999999",
        false,
        Payload::None,
        404,
    )
    .await;
    t.row(
        "sweep_points",
        M::GET,
        &format!("{w1p}/points?limit=10&after=-1"),
        false,
        Payload::None,
        200,
    )
    .await;
    t.row(
        "sweep_points",
        M::GET,
        "/api/v1/sweeps/x/points",
        false,
        Payload::None,
        400,
    )
    .await;
    t.row(
        "sweep_points",
        M::GET,
        "/api/v1/sweeps/999999/points",
        false,
        Payload::None,
        404,
    )
    .await;
    t.row(
        "sweep_points",
        M::GET,
        &format!("{w1p}/points?limit=5001"),
        false,
        Payload::None,
        422,
    )
    .await;
    // The queued job can be reordered; the running one cannot.
    let w2r = format!("/api/v1/jobs/{w2_job}/reorder");
    t.row(
        "job_reorder",
        M::POST,
        &w2r,
        true,
        j(json!({"priority": 5})),
        200,
    )
    .await;
    t.row(
        "job_reorder",
        M::POST,
        &w2r,
        false,
        j(json!({"priority": 5})),
        401,
    )
    .await;
    t.row(
        "job_reorder",
        M::POST,
        "/api/v1/jobs/x/reorder",
        true,
        j(json!({"priority": 5})),
        400,
    )
    .await;
    t.row(
        "job_reorder",
        M::POST,
        "/api/v1/jobs/999999/reorder",
        true,
        j(json!({"priority": 5})),
        404,
    )
    .await;
    t.row("job_reorder", M::POST, &w2r, true, j(json!({})), 422)
        .await;
    t.row(
        "job_reorder",
        M::POST,
        &w2r,
        true,
        // Past i64: refused, not saturated to i64::MIN.
        Payload::Raw(
            "application/json",
            br#"{"priority": -9223372036854775809}"#.to_vec(),
        ),
        422,
    )
    .await;
    t.row(
        "job_reorder",
        M::POST,
        &w2r,
        true,
        j(json!({"priority": 1, "pad": "x".repeat(3 << 20)})),
        413,
    )
    .await;
    let w1_job = sc["job"]["id"].as_i64().unwrap();
    t.row(
        "job_reorder",
        M::POST,
        &format!("/api/v1/jobs/{w1_job}/reorder"),
        true,
        j(json!({"priority": 5})),
        409,
    )
    .await;
    // Instrument jobs queue behind the sweep.
    t.row(
        "instrument_status",
        M::GET,
        "/api/v1/instrument",
        false,
        Payload::None,
        200,
    )
    .await;
    let w = t
        .row(
            "workers_list",
            M::GET,
            "/api/v1/workers",
            false,
            Payload::None,
            200,
        )
        .await;
    assert!(w["items"].is_array(), "{w}");
    // One page of one (this serve is the only process): no next page; after the last id,
    // nothing; an unreadable or out-of-range limit names its problem.
    let one = t
        .row(
            "workers_list",
            M::GET,
            "/api/v1/workers?limit=1",
            false,
            Payload::None,
            200,
        )
        .await;
    assert_eq!(one["items"].as_array().map(Vec::len), Some(1), "{one}");
    assert!(one["next_after"].is_null(), "{one}");
    let last = one["items"][0]["id"].as_str().unwrap().to_string();
    let past = t
        .row(
            "workers_list",
            M::GET,
            &format!("/api/v1/workers?after={last}"),
            false,
            Payload::None,
            200,
        )
        .await;
    assert_eq!(past["items"], json!([]), "{past}");
    t.row(
        "workers_list",
        M::GET,
        "/api/v1/workers?limit=many",
        false,
        Payload::None,
        400,
    )
    .await;
    t.row(
        "workers_list",
        M::GET,
        "/api/v1/workers?limit=0",
        false,
        Payload::None,
        422,
    )
    .await;
    t.row(
        "instrument_ports",
        M::GET,
        "/api/v1/instrument/ports",
        false,
        Payload::None,
        200,
    )
    .await;
    t.row(
        "instrument_home",
        M::POST,
        "/api/v1/instrument/home",
        true,
        Payload::None,
        202,
    )
    .await;
    t.row(
        "instrument_home",
        M::POST,
        "/api/v1/instrument/home",
        false,
        Payload::None,
        401,
    )
    .await;
    t.row(
        "instrument_move",
        M::POST,
        "/api/v1/instrument/move",
        true,
        j(json!({"position_deg": 5.0})),
        202,
    )
    .await;
    t.row(
        "instrument_move",
        M::POST,
        "/api/v1/instrument/move",
        false,
        j(json!({"position_deg": 5.0})),
        401,
    )
    .await;
    t.row(
        "instrument_move",
        M::POST,
        "/api/v1/instrument/move",
        true,
        j(json!({"position_deg": 500.0})),
        422,
    )
    .await;
    t.row(
        "instrument_move",
        M::POST,
        "/api/v1/instrument/move",
        true,
        Payload::Raw("application/json", b"{".to_vec()),
        400,
    )
    .await;
    t.row(
        "instrument_move",
        M::POST,
        "/api/v1/instrument/move",
        true,
        j(json!({"position_deg": 1.0, "pad": "x".repeat(3 << 20)})),
        413,
    )
    .await;
    // Fault injection into the simulated instruments: a fault that disarms the others, so
    // the rows after it see healthy devices.
    let sim = "/api/v1/instrument/sim/faults";
    let cleared = t
        .row(
            "instrument_sim_fault",
            M::POST,
            sim,
            true,
            j(json!({"fault": "camera_clear"})),
            200,
        )
        .await;
    assert_eq!(cleared["device"], "camera", "{cleared}");
    t.row(
        "instrument_sim_fault",
        M::POST,
        sim,
        false,
        j(json!({"fault": "motor_clear"})),
        401,
    )
    .await;
    t.row(
        "instrument_sim_fault",
        M::POST,
        sim,
        true,
        j(json!({"fault": "camera_busy", "count": 0})),
        422,
    )
    .await;
    t.row(
        "instrument_sim_fault",
        M::POST,
        sim,
        true,
        j(json!({"fault": "motor_clear", "count": 3})),
        409,
    )
    .await;
    t.row(
        "instrument_sim_fault",
        M::POST,
        sim,
        true,
        Payload::Raw("application/json", b"{".to_vec()),
        400,
    )
    .await;
    t.row(
        "instrument_sim_fault",
        M::POST,
        sim,
        true,
        j(json!({"fault": "motor_clear", "pad": "x".repeat(3 << 20)})),
        413,
    )
    .await;
    // Pause, resume, cancel the running sweep; the old `abort` path (deprecated) on the
    // queued one.
    let act = |w: &str, a: &str| format!("{w}/{a}");
    t.row(
        "sweep_resume",
        M::POST,
        &act(&w1p, "resume"),
        true,
        Payload::None,
        409,
    )
    .await;
    t.row(
        "sweep_pause",
        M::POST,
        &act(&w1p, "pause"),
        true,
        Payload::None,
        202,
    )
    .await;
    t.row(
        "sweep_pause",
        M::POST,
        &act(&w1p, "pause"),
        false,
        Payload::None,
        401,
    )
    .await;
    t.row(
        "sweep_pause",
        M::POST,
        "/api/v1/sweeps/x/pause",
        true,
        Payload::None,
        400,
    )
    .await;
    t.row(
        "sweep_pause",
        M::POST,
        "/api/v1/sweeps/999999/pause",
        true,
        Payload::None,
        404,
    )
    .await;
    t.wait(&w1p, 60, |v| v["state"] == "paused").await;
    t.row(
        "sweep_pause",
        M::POST,
        &act(&w1p, "pause"),
        true,
        Payload::None,
        409,
    )
    .await;
    t.row(
        "sweep_resume",
        M::POST,
        &act(&w1p, "resume"),
        true,
        Payload::None,
        202,
    )
    .await;
    // Once the resumed sweep has stored a point, its intensity map (the one the camera made).
    t.wait(&w1p, 60, |v| v["points_stored"].as_i64().unwrap_or(0) >= 1)
        .await;
    t.row(
        "sweep_point_map",
        M::GET,
        &format!("{w1p}/points/0/map"),
        false,
        Payload::None,
        200,
    )
    .await;
    t.row(
        "sweep_point_map",
        M::GET,
        &format!("{w1p}/points/x/map"),
        false,
        Payload::None,
        400,
    )
    .await;
    t.row(
        "sweep_point_map",
        M::GET,
        &format!("{w1p}/points/999999/map"),
        false,
        Payload::None,
        404,
    )
    .await;
    t.row(
        "sweep_resume",
        M::POST,
        &act(&w1p, "resume"),
        false,
        Payload::None,
        401,
    )
    .await;
    t.row(
        "sweep_resume",
        M::POST,
        "/api/v1/sweeps/x/resume",
        true,
        Payload::None,
        400,
    )
    .await;
    t.row(
        "sweep_resume",
        M::POST,
        "/api/v1/sweeps/999999/resume",
        true,
        Payload::None,
        404,
    )
    .await;
    let w2p = format!("/api/v1/sweeps/{w2}");
    t.row(
        "sweep_abort",
        M::POST,
        &act(&w2p, "abort"),
        true,
        Payload::None,
        202,
    )
    .await;
    t.row(
        "sweep_abort",
        M::POST,
        &act(&w2p, "abort"),
        false,
        Payload::None,
        401,
    )
    .await;
    t.row(
        "sweep_abort",
        M::POST,
        "/api/v1/sweeps/x/abort",
        true,
        Payload::None,
        400,
    )
    .await;
    t.row(
        "sweep_abort",
        M::POST,
        "/api/v1/sweeps/999999/abort",
        true,
        Payload::None,
        404,
    )
    .await;
    t.row(
        "sweep_abort",
        M::POST,
        &act(&w2p, "abort"),
        true,
        Payload::None,
        409,
    )
    .await;
    t.row(
        "sweep_cancel",
        M::POST,
        &act(&w1p, "cancel"),
        true,
        Payload::None,
        202,
    )
    .await;
    t.row(
        "sweep_cancel",
        M::POST,
        &act(&w1p, "cancel"),
        false,
        Payload::None,
        401,
    )
    .await;
    t.row(
        "sweep_cancel",
        M::POST,
        "/api/v1/sweeps/x/cancel",
        true,
        Payload::None,
        400,
    )
    .await;
    t.row(
        "sweep_cancel",
        M::POST,
        "/api/v1/sweeps/999999/cancel",
        true,
        Payload::None,
        404,
    )
    .await;
    t.wait(&w1p, 60, |v| v["state"] == "aborted").await;
    t.row(
        "sweep_cancel",
        M::POST,
        &act(&w1p, "cancel"),
        true,
        Payload::None,
        409,
    )
    .await;
    t.row(
        "instrument_stop",
        M::POST,
        "/api/v1/instrument/stop",
        true,
        Payload::None,
        200,
    )
    .await;
    t.row(
        "instrument_stop",
        M::POST,
        "/api/v1/instrument/stop",
        false,
        Payload::None,
        401,
    )
    .await;

    // Calibrations (the 201 needs a real reference sweep; see PROVOKED_ELSEWHERE).
    let cal = |w: i64, p: i64| json!({"sweep_id": w, "prediction_id": p});
    t.row(
        "calibrations_create",
        M::POST,
        "/api/v1/calibrations",
        false,
        j(cal(w1, p1)),
        401,
    )
    .await;
    t.row(
        "calibrations_create",
        M::POST,
        "/api/v1/calibrations",
        true,
        j(cal(999999, p1)),
        404,
    )
    .await;
    t.row(
        "calibrations_create",
        M::POST,
        "/api/v1/calibrations",
        true,
        // w2 was aborted while queued: no stored point to fit G to (w1 is still measuring
        // and may have enough points by now).
        j(cal(w2, p1)),
        409,
    )
    .await;
    t.row(
        "calibrations_create",
        M::POST,
        "/api/v1/calibrations",
        true,
        j(json!({"sweep_id": w1, "prediction_id": p1, "setup": "s".repeat(201)})),
        422,
    )
    .await;
    t.row(
        "calibrations_create",
        M::POST,
        "/api/v1/calibrations",
        true,
        Payload::Raw("application/json", b"{]".to_vec()),
        400,
    )
    .await;
    t.row(
        "calibrations_create",
        M::POST,
        "/api/v1/calibrations",
        true,
        j(json!({"sweep_id": 1, "prediction_id": 1, "setup": "s".repeat(3 << 20)})),
        413,
    )
    .await;
    t.row(
        "calibrations_list",
        M::GET,
        "/api/v1/calibrations?limit=3",
        false,
        Payload::None,
        200,
    )
    .await;
    t.row(
        "calibrations_list",
        M::GET,
        "/api/v1/calibrations?before=x",
        false,
        Payload::None,
        400,
    )
    .await;
    t.row(
        "calibrations_list",
        M::GET,
        "/api/v1/calibrations?limit=0",
        false,
        Payload::None,
        422,
    )
    .await;
    t.row(
        "calibration_get",
        M::GET,
        "/api/v1/calibrations/x",
        false,
        Payload::None,
        400,
    )
    .await;
    t.row(
        "calibration_get",
        M::GET,
        "/api/v1/calibrations/999999",
        false,
        Payload::None,
        404,
    )
    .await;

    // Deleting: a sample with sweeps is kept; an empty one goes.
    t.row("sample_delete", M::DELETE, &s1p, true, Payload::None, 409)
        .await;
    t.row("sample_delete", M::DELETE, &s1p, false, Payload::None, 401)
        .await;
    t.row(
        "sample_delete",
        M::DELETE,
        "/api/v1/samples/x",
        true,
        Payload::None,
        400,
    )
    .await;
    t.row(
        "sample_delete",
        M::DELETE,
        "/api/v1/samples/999999",
        true,
        Payload::None,
        404,
    )
    .await;
    t.row(
        "sample_delete",
        M::DELETE,
        &format!("/api/v1/samples/{s2}"),
        true,
        Payload::None,
        204,
    )
    .await;

    // Operations endpoints.
    t.row("healthz", M::GET, "/healthz", false, Payload::None, 200)
        .await;
    t.row("metrics", M::GET, "/metrics", false, Payload::None, 200)
        .await;

    // The table against the document: every documented status has a row or a reason.
    let mut documented = BTreeSet::new();
    for item in doc["paths"].as_object().unwrap().values() {
        for (m, op) in item.as_object().unwrap() {
            if !["get", "post", "patch", "delete"].contains(&m.as_str()) {
                continue;
            }
            let id = op["operationId"].as_str().unwrap().to_string();
            for status in op["responses"].as_object().unwrap().keys() {
                documented.insert((id.clone(), status.clone()));
            }
        }
    }
    let elsewhere: BTreeSet<(String, String)> = PROVOKED_ELSEWHERE
        .iter()
        .map(|(o, s, _)| (o.to_string(), s.to_string()))
        .collect();
    let undocumented: Vec<_> = t.seen.difference(&documented).collect();
    assert!(
        undocumented.is_empty(),
        "answered but not documented: {undocumented:?}"
    );
    let missing: Vec<_> = documented
        .difference(&t.seen)
        .filter(|k| !elsewhere.contains(*k))
        .collect();
    assert!(
        missing.is_empty(),
        "documented but no row provokes it: {missing:?}"
    );
    // Teardown only: a graceful stop waits for predictions the table queued to finish, which
    // under load can take longer than this test should; the stop itself is tested in server.rs.
    let _ = timeout(Duration::from_secs(60), srv.shutdown()).await;
}

/// Every paginated list of the document pages the same way: newest first, at most `limit`
/// items, `next_before` the cursor of the next page and null on the last. Walking each list
/// two items at a time by its `next_before` gives exactly the one-page list, in order, each
/// item once.
/// Walks the list at `path` two items a page, the cursor going back as `param` from the
/// response's `next_<param>`, and checks that the pages together are the single page of 500
/// (which must hold all); returns each item's `key` in order.
async fn walk_pages(app: &axum::Router, path: &str, param: &str, key: &str) -> Vec<Value> {
    let keys = |v: &Value| -> Vec<Value> {
        v["items"]
            .as_array()
            .unwrap_or_else(|| panic!("{path}: no items: {v}"))
            .iter()
            .map(|i| i[key].clone())
            .collect()
    };
    let next = format!("next_{param}");
    let all = send(
        app,
        Method::GET,
        &format!("{path}?limit=500"),
        true,
        Payload::None,
    )
    .await;
    assert_eq!(all.status, 200, "{path}: {}", all.body);
    assert!(all.body[&next].is_null(), "{path}: one page holds all");
    let want = keys(&all.body);
    let (mut got, mut cursor, mut pages) = (Vec::new(), None::<String>, 0);
    loop {
        let q = cursor
            .as_ref()
            .map_or(String::new(), |c| format!("&{param}={c}"));
        let r = send(
            app,
            Method::GET,
            &format!("{path}?limit=2{q}"),
            true,
            Payload::None,
        )
        .await;
        assert_eq!(r.status, 200, "{path}: {}", r.body);
        let page = keys(&r.body);
        assert!(page.len() <= 2, "{path}: {} items for limit 2", page.len());
        got.extend(page);
        pages += 1;
        assert!(pages <= want.len() + 1, "{path}: {next} never ends");
        match &r.body[&next] {
            Value::Null => break,
            Value::String(c) => cursor = Some(c.clone()),
            v => cursor = Some(v.to_string()),
        }
    }
    assert_eq!(got, want, "{path}: walked by {next}");
    want
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_list_walked_by_its_cursor_is_the_whole_list_once_in_order() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = test_config(dir.path());
    let doc = gonio::api::openapi::document(&cfg);
    let srv = timeout(Duration::from_secs(60), server::start(cfg))
        .await
        .unwrap()
        .unwrap();
    let app = gonio::api::router(srv.state.clone());
    let mut samples = Vec::new();
    for i in 0..5 {
        let body = json!({"name": format!("page-{i}"), "material": "al"});
        let r = send(
            &app,
            Method::POST,
            "/api/v1/samples",
            true,
            Payload::Json(body),
        )
        .await;
        assert_eq!(r.status, 201, "{}", r.body);
        samples.push(r.body["id"].as_i64().unwrap());
    }
    let gsf = synthetic_gsf(5);
    for _ in 0..3 {
        let path = format!("/api/v1/samples/{}/afm", samples[0]);
        let files = multipart(&[("a.gsf", &gsf)], &[("azimuth_deg", "0")]);
        let r = send(&app, Method::POST, &path, true, files).await;
        assert_eq!(r.status, 201, "{}", r.body);
    }
    for _ in 0..3 {
        let body = json!({"sample_id": samples[0], "theta_l": {"from": -30, "to": -20, "step": 5}});
        let r = send(
            &app,
            Method::POST,
            "/api/v1/predictions",
            true,
            Payload::Json(body),
        )
        .await;
        assert_eq!(r.status, 202, "{}", r.body);
    }
    let mut walked = std::collections::BTreeMap::new();
    for (template, item) in doc["paths"].as_object().unwrap() {
        let Some(op) = item.get("get") else { continue };
        let params = op["parameters"].as_array().cloned().unwrap_or_default();
        // Lists newest first by an id cursor (`before` → `next_before`); the step-ordered
        // sweep points and the workers page by `after` instead (below).
        if !params.iter().any(|p| p["name"] == "before") {
            continue;
        }
        let path = template.replace("{id}", &samples[0].to_string());
        assert!(!path.contains('{'), "{template}: unknown path parameter");
        let want = walk_pages(&app, &path, "before", "id").await;
        let ids: Vec<i64> = want.iter().map(|v| v.as_i64().unwrap()).collect();
        assert!(
            ids.windows(2).all(|w| w[0] > w[1]),
            "{path}: not newest first: {ids:?}"
        );
        walked.insert(op["operationId"].as_str().unwrap().to_string(), want.len());
    }
    // The test walked real pages: every list the service has, three of them several pages long.
    for op in [
        "samples_list",
        "afm_list",
        "predictions_list",
        "jobs_list",
        "sweeps_list",
        "calibrations_list",
    ] {
        assert!(walked.contains_key(op), "{op} is not paginated: {walked:?}");
    }
    for (op, n) in [
        ("samples_list", 5),
        ("afm_list", 3),
        ("predictions_list", 3),
    ] {
        assert_eq!(walked[op], n, "{walked:?}");
    }
    assert!(walked["jobs_list"] >= 3, "{walked:?}");

    // The lists in step or id order page by `after` → `next_after`: a finished sweep's points
    // (five steps) and the workers (this serve).
    let body = json!({"sample_id": samples[0], "plan": {"theta_l_deg": [-40, -35, -30, -25, -20], "settle_s": 0.0}});
    let r = send(
        &app,
        Method::POST,
        "/api/v1/sweeps",
        true,
        Payload::Json(body),
    )
    .await;
    assert!(r.status == 201 || r.status == 202, "{}", r.body);
    let sweep = r.body["sweep"]["id"].as_i64().unwrap();
    let deadline = std::time::Instant::now() + Duration::from_secs(90);
    loop {
        let r = send(
            &app,
            Method::GET,
            &format!("/api/v1/sweeps/{sweep}"),
            true,
            Payload::None,
        )
        .await;
        if r.body["state"] == "completed" {
            break;
        }
        assert!(
            !["failed", "aborted"].contains(&r.body["state"].as_str().unwrap_or("")),
            "{}",
            r.body
        );
        assert!(
            std::time::Instant::now() < deadline,
            "sweep did not finish: {}",
            r.body
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let mut walked_after = std::collections::BTreeMap::new();
    for (template, item) in doc["paths"].as_object().unwrap() {
        let Some(op) = item.get("get") else { continue };
        let params = op["parameters"].as_array().cloned().unwrap_or_default();
        if !params.iter().any(|p| p["name"] == "after") {
            continue;
        }
        let path = template.replace("{id}", &sweep.to_string());
        assert!(!path.contains('{'), "{template}: unknown path parameter");
        let key = if template.contains("/points") {
            "step_index"
        } else {
            "id"
        };
        let want = walk_pages(&app, &path, "after", key).await;
        walked_after.insert(op["operationId"].as_str().unwrap().to_string(), want.len());
    }
    assert_eq!(
        walked_after.get("sweep_points"),
        Some(&5),
        "{walked_after:?}"
    );
    assert!(
        walked_after.contains_key("workers_list"),
        "{walked_after:?}"
    );
}
