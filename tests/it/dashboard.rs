//! The dashboard end to end in a real headless Chromium (Debian's `chromium` and
//! `chromium-driver`), driven over WebDriver (fantoccini → chromedriver) against the real
//! server with the emulated motor and the simulated camera, as a person would use it: forms,
//! buttons, the key dialog. Screenshots are written to `target/dashboard-screenshots/` (paths
//! printed). Skipped with a message when chromium or chromedriver is not installed; `.ci/run`
//! installs both. Every wait is bounded.

use fantoccini::{Client, ClientBuilder, Locator};
use gonio::api::server::{self, RunningServer};
use gonio::config::Config;
use serde_json::{Value, json};
use std::future::Future;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use tokio::time::timeout;

const KEY: &str = "dash-key-0123456789";
const LAPTOP: (u32, u32) = (1366, 900);
const TABLET: (u32, u32) = (820, 1180);

fn which(name: &str) -> Option<PathBuf> {
    std::env::var_os("PATH")?
        .to_str()?
        .split(':')
        .map(|d| Path::new(d).join(name))
        .find(|p| p.is_file())
}

fn browser() -> Option<(PathBuf, PathBuf)> {
    let chromium = which("chromium").or_else(|| which("chromium-browser"))?;
    Some((chromium, which("chromedriver")?))
}

fn test_config(dir: &Path, settle_s: f64) -> Config {
    let mut cfg = Config {
        listen: "127.0.0.1:0".parse().unwrap(),
        data_dir: dir.to_path_buf(),
        ..Default::default()
    };
    cfg.api.keys = vec![KEY.to_string()];
    cfg.sweep.settle_s = settle_s;
    cfg.sim.time_scale = 50.0;
    cfg.motor.port = "sim".into();
    cfg
}

/// chromedriver on a free port, stopped (with its browser) on drop.
struct Driver {
    child: Child,
    url: String,
}

impl Drop for Driver {
    fn drop(&mut self) {
        // SIGTERM lets chromedriver close the browser it started; then make sure it is gone.
        let pid = nix::unistd::Pid::from_raw(self.child.id() as i32);
        let _ = nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGTERM);
        let deadline = Instant::now() + Duration::from_secs(3);
        while Instant::now() < deadline {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

async fn start_driver(chromedriver: &Path) -> Driver {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let child = Command::new(chromedriver)
        .arg(format!("--port={port}"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("chromedriver starts");
    let d = Driver {
        child,
        url: format!("http://127.0.0.1:{port}"),
    };
    let http = reqwest::Client::new();
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        if let Ok(r) = http.get(format!("{}/status", d.url)).send().await
            && r.status().is_success()
        {
            return d;
        }
        assert!(
            Instant::now() < deadline,
            "chromedriver did not answer in 20 s"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

async fn open_browser(d: &Driver, chromium: &Path, profile: &Path) -> Client {
    let mut caps = serde_json::Map::new();
    caps.insert(
        "goog:chromeOptions".into(),
        json!({
            "binary": chromium,
            "args": [
                "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
                "--disable-background-networking", "--disable-component-update", "--disable-sync",
                "--disable-dev-shm-usage", "--hide-scrollbars",
                format!("--user-data-dir={}", profile.display()),
                format!("--window-size={},{}", LAPTOP.0, LAPTOP.1),
            ],
        }),
    );
    let connector = hyper_util::client::legacy::connect::HttpConnector::new();
    timeout(
        Duration::from_secs(30),
        ClientBuilder::new(connector)
            .capabilities(caps)
            .connect(&d.url),
    )
    .await
    .expect("the browser starts within 30 s")
    .expect("WebDriver session")
}

fn shots_dir() -> PathBuf {
    let target = std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("target"));
    let dir = target.join("dashboard-screenshots");
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A page-size screenshot (the window grown to the page's height) at `width`.
async fn shot(c: &Client, name: &str, width: u32) -> PathBuf {
    c.set_window_size(width, 900).await.unwrap();
    c.execute("window.scrollTo(0, 0)", vec![]).await.unwrap();
    let h = c
        .execute("return document.documentElement.scrollHeight", vec![])
        .await
        .unwrap()
        .as_u64()
        .unwrap_or(900) as u32;
    c.set_window_size(width, h.clamp(600, 4000)).await.unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let png = c.screenshot().await.unwrap();
    let path = shots_dir().join(format!("{name}.png"));
    std::fs::write(&path, png).unwrap();
    println!("dashboard screenshot: {}", path.display());
    c.set_window_size(width, 900).await.unwrap();
    path
}

/// Evaluates a JavaScript expression until it is truthy; returns its value (bounded).
async fn until(c: &Client, secs: u64, what: &str, expr: &str) -> Value {
    let deadline = Instant::now() + Duration::from_secs(secs);
    let script = format!("try {{ return ({expr}); }} catch (e) {{ return null; }}");
    loop {
        let v = c.execute(&script, vec![]).await.unwrap();
        let truthy = match &v {
            Value::Null => false,
            Value::Bool(b) => *b,
            Value::Number(n) => n.as_f64() != Some(0.0),
            Value::String(s) => !s.is_empty(),
            _ => true,
        };
        if truthy {
            return v;
        }
        if Instant::now() > deadline {
            let alert = c
                .execute(
                    "return [document.querySelector('#alert').textContent, window.gonioErrors || [], document.body.innerText.slice(0, 3000)]",
                    vec![],
                )
                .await
                .unwrap_or(Value::Null);
            panic!("{what}: not true within {secs} s: {expr} (page alert, errors, text: {alert})");
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// The text of the element `css` names; found again when the page has just replaced it (the
/// lists re-render on every event, as for [`click`]).
async fn text(c: &Client, css: &str) -> String {
    let mut tries = 0;
    loop {
        let e = c.find(Locator::Css(css)).await.unwrap();
        match e.text().await {
            Ok(t) => return t,
            Err(err) if tries < 10 => {
                tries += 1;
                eprintln!("text of {css}: {err}; finding it again");
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
            Err(err) => panic!("text of {css}: {err}"),
        }
    }
}

async fn fill(c: &Client, css: &str, value: &str) {
    let e = c.find(Locator::Css(css)).await.unwrap();
    e.clear().await.unwrap();
    e.send_keys(value).await.unwrap();
}

/// Clicks the element `css` names. The page re-renders lists on every event, so an element
/// found a moment ago may have been replaced: then it is found again (bounded).
async fn click(c: &Client, css: &str) {
    let mut tries = 0;
    loop {
        let e = c.find(Locator::Css(css)).await.unwrap();
        match e.click().await {
            Ok(()) => return,
            Err(err) if tries < 10 => {
                tries += 1;
                eprintln!("click {css}: {err}; finding it again");
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
            Err(err) => panic!("click {css}: {err}"),
        }
    }
}

/// Answers the key dialog when the page asks for the key.
async fn give_key(c: &Client, key: &str) {
    until(
        c,
        10,
        "the key dialog opens",
        "document.querySelector('#key-dialog').open",
    )
    .await;
    fill(c, "#key-input", key).await;
    click(c, "#key-form button[type=submit]").await;
    until(
        c,
        5,
        "the key dialog closes",
        "!document.querySelector('#key-dialog').open",
    )
    .await;
}

/// Runs `body` with a browser on a fresh profile and a fresh server; the browser session is
/// closed and chromedriver stopped whatever the body does.
/// `settle_s` (real seconds per step) sets how long a sweep lasts whatever the machine's speed.
async fn with_dashboard<F, Fut>(name: &str, settle_s: f64, body: F)
where
    F: FnOnce(Client, RunningServer) -> Fut,
    Fut: Future<Output = ()> + Send + 'static,
{
    let Some((chromium, chromedriver)) = browser() else {
        eprintln!(
            "SKIPPED dashboard::{name}: chromium and chromedriver are not installed \
             (Debian: apt-get install chromium chromium-driver; .ci/run does this)"
        );
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let profile = tempfile::tempdir().unwrap();
    let srv = timeout(
        Duration::from_secs(60),
        server::start(test_config(dir.path(), settle_s)),
    )
    .await
    .expect("server starts")
    .unwrap();
    let driver = start_driver(&chromedriver).await;
    let c = open_browser(&driver, &chromium, profile.path()).await;
    c.set_window_size(LAPTOP.0, LAPTOP.1).await.unwrap();
    let started = Instant::now();
    let outcome = tokio::spawn(body(c.clone(), srv)).await;
    let _ = c.close().await;
    drop(driver);
    println!(
        "dashboard::{name}: {:.1} s in the browser",
        started.elapsed().as_secs_f64()
    );
    if let Err(e) = outcome {
        std::panic::resume_unwind(e.into_panic());
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn queue_a_sweep_watch_it_grow_cancel_a_job_and_see_a_bad_upload_refused() {
    // One second per step: the first sweep (17 steps) still runs while two more are queued,
    // reordered and cancelled from the page, however fast the machine.
    with_dashboard("sweep_flow", 1.0, |c, srv| async move {
        let base = format!("http://{}", srv.addr);
        c.goto(&format!("{base}/")).await.unwrap();
        until(&c, 20, "the page starts", "document.body.dataset.ready === 'true'").await;
        assert_eq!(c.title().await.unwrap(), "gonio lab dashboard");
        until(&c, 10, "the event stream is live", "document.querySelector('#live').textContent.includes('live')").await;
        let facts = text(&c, "#inst-facts").await;
        assert!(facts.contains("simulated instruments") && facts.contains("Soft limits"), "{facts}");

        // New sample: the first change asks for the key.
        fill(&c, "#sample-form input[name=name]", "Al-dash").await;
        click(&c, "#sample-form button[type=submit]").await;
        give_key(&c, KEY).await;
        until(&c, 10, "the sample is created", "document.querySelector('#sample-form .msg').textContent.includes('done')").await;
        until(&c, 10, "the sample is offered", "[...document.querySelectorAll('#sweep-form select[name=sample] option')].some(o => o.textContent.includes('Al-dash'))").await;

        // Keyboard: Enter on the focused STOP button stops the stage (one key, no queue).
        let stop = c.find(Locator::Css("#inst-stop")).await.unwrap();
        stop.send_keys("\u{E007}").await.unwrap();
        until(&c, 10, "stop by keyboard", "document.querySelector('#inst-msg').textContent.includes('stop: done')").await;

        // A file that is no AFM scan: refused with the file named, nothing stored.
        let bad = tempfile::Builder::new().suffix(".gsf").tempfile().unwrap();
        std::fs::write(bad.path(), b"this is not an AFM scan\n").unwrap();
        let input = c.find(Locator::Css("#upload-files")).await.unwrap();
        input.send_keys(&bad.path().display().to_string()).await.unwrap();
        until(&c, 5, "the chosen file is listed", "document.querySelector('#upload-list').textContent.includes('.gsf')").await;
        click(&c, "#upload-form button[type=submit]").await;
        let msg = until(&c, 15, "the upload error shows", "(() => { const m = document.querySelector('#upload-form .msg'); return m.classList.contains('error') && m.textContent; })()").await;
        let msg = msg.as_str().unwrap().to_string();
        let name = bad.path().file_name().unwrap().to_str().unwrap();
        assert!(msg.contains("failed") && msg.contains(name), "{msg}");
        let batches = text(&c, "#batches").await;
        assert!(batches.contains("No AFM data"), "nothing stored: {batches}");

        // A sweep from the form: preview first, then queue.
        fill(&c, "#sweep-form input[name=theta_l_from_deg]", "-44").await;
        fill(&c, "#sweep-form input[name=theta_l_to_deg]", "-4").await;
        fill(&c, "#sweep-form input[name=fine_step_deg]", "2").await;
        fill(&c, "#sweep-form input[name=coarse_step_deg]", "4").await;
        click(&c, "#sweep-preview").await;
        let preview = until(&c, 10, "the dry run shows", "document.querySelector('#preview').textContent").await;
        let preview = preview.as_str().unwrap().to_string();
        let steps: usize = preview.split(' ').next().unwrap().parse().unwrap_or_else(|_| panic!("{preview}"));
        assert!(steps >= 10, "{preview}");
        assert!(preview.contains("within the stage limits"), "{preview}");
        click(&c, "#sweep-form button[type=submit]").await;
        until(&c, 10, "the sweep is queued", "document.querySelector('#sweep-form .msg').textContent.includes('queued as job')").await;

        // The progress bar advances and the curve grows, point by point.
        let bar = "document.querySelector('#running [role=progressbar]')";
        let first = until(&c, 60, "a progress bar with a value", &format!("{bar} && Number({bar}.getAttribute('aria-valuenow')) > 0 && Number({bar}.getAttribute('aria-valuenow'))")).await;
        let first = first.as_f64().unwrap();
        let pts = "Number(document.querySelector('#sweep-chart').dataset.points || 0)";
        let p1 = until(&c, 30, "the first points are drawn", &format!("{pts} >= 2 && {pts}")).await.as_f64().unwrap();
        let step_text = text(&c, "#running .step").await;
        assert!(step_text.contains("step") && step_text.contains("θl"), "{step_text}");
        assert!(text(&c, "#running .eta").await.starts_with("ETA"));
        shot(&c, "laptop-sweep-running", LAPTOP.0).await;
        // Pause from the page: the sweep stops after its point and says why; resume goes on.
        click(&c, "#sweep-pause").await;
        until(&c, 30, "the sweep pauses", "document.querySelector('#sweep-state').textContent.includes('paused')").await;
        let why = text(&c, "#operator").await;
        assert!(why.contains("Paused"), "{why}");
        assert!(text(&c, "#running .eta").await.contains("paused"));
        click(&c, "#sweep-resume").await;
        until(&c, 30, "the sweep runs again", "document.querySelector('#sweep-state').textContent.includes('running')").await;
        let later = until(&c, 60, "the bar advances", &format!("Number({bar} && {bar}.getAttribute('aria-valuenow')) > {first} && Number({bar}.getAttribute('aria-valuenow'))")).await;
        assert!(later.as_f64().unwrap() > first);
        let p2 = until(&c, 60, "the curve grows", &format!("{pts} > {p1} && {pts}")).await.as_f64().unwrap();
        assert!(p2 > p1);
        let markers = c.execute("return document.querySelectorAll('#sweep-chart svg g[data-series] circle').length", vec![]).await.unwrap();
        assert!(markers.as_u64().unwrap() >= p2 as u64, "one marker per point: {markers} < {p2}");
        // The latest point's intensity map is shown (a decoded PNG), with what it is.
        let map_w = until(&c, 20, "the intensity map shows", "(() => { const i = document.querySelector('#sweep-map-img'); return !document.querySelector('#sweep-map').hidden && i.complete && i.naturalWidth; })()").await;
        assert!(map_w.as_u64().unwrap() >= 16, "a preview, not a placeholder: {map_w} px wide");
        let cap = text(&c, "#sweep-map-cap").await;
        assert!(cap.contains("θl =") && cap.contains("ROI") && cap.contains("saturated"), "{cap}");

        // Two more sweeps wait in the queue; the second is moved up, then the first cancelled.
        click(&c, "#sweep-form button[type=submit]").await;
        until(&c, 15, "the second sweep is queued", "document.querySelectorAll('#queued button.cancel').length === 1").await;
        click(&c, "#sweep-form button[type=submit]").await;
        let order = "[...document.querySelectorAll('#queued tr')].map(r => r.id).join(' ')";
        let before = until(&c, 15, "the third sweep is queued", &format!("document.querySelectorAll('#queued button.cancel').length === 2 && {order}")).await;
        let before: Vec<String> = before.as_str().unwrap().split(' ').map(String::from).collect();
        click(&c, &format!("#{} button.up", before[1])).await;
        let swapped = format!("{} {}", before[1], before[0]);
        until(&c, 15, "the moved job is first", &format!("{order} === '{swapped}'")).await;
        let row = before[1].clone();
        click(&c, &format!("#{row} button.cancel")).await;
        let hist = until(&c, 15, "the cancelled job is in the history", &format!("(() => {{ const r = document.querySelector('#history #{row}'); return r && r.textContent; }})()")).await;
        assert!(hist.as_str().unwrap().contains("cancelled"), "{hist}");
        let left = before[0].clone();
        click(&c, &format!("#{left} button.cancel")).await;
        until(&c, 15, "the other queued job is cancelled", &format!("!!document.querySelector('#history #{left}')")).await;
        shot(&c, "laptop-after-cancel", LAPTOP.0).await;

        // The running sweep ends; its row in the history says so.
        until(&c, 120, "the first sweep completes", "document.querySelector('#sweep-state').textContent.includes('completed') || !document.querySelector('#running [role=progressbar]')").await;
        shot(&c, "tablet-sweep-done", TABLET.0).await;
        // Linear axis on request.
        click(&c, "input[name=sweep-scale][value=linear]").await;
        let axis = text(&c, "#sweep-chart").await;
        assert!(!axis.contains("log scale"), "{axis}");
        srv.shutdown().await;
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_operator_is_asked_to_turn_the_sample_and_a_wrong_key_shows_401() {
    with_dashboard("operator_and_401", 0.05, |c, srv| async move {
        let base = format!("http://{}", srv.addr);
        c.goto(&format!("{base}/")).await.unwrap();
        until(&c, 20, "the page starts", "document.body.dataset.ready === 'true'").await;

        // A wrong key: the change is refused and the page says 401 plainly.
        click(&c, "#key-set").await;
        give_key(&c, "not-the-key-000000").await;
        click(&c, "#inst-home").await;
        let alert = until(&c, 10, "the 401 shows", "!document.querySelector('#alert').hidden && document.querySelector('#alert').textContent").await;
        let alert = alert.as_str().unwrap().to_string();
        assert!(alert.contains("401") && alert.contains("refused"), "{alert}");
        let msg = text(&c, "#inst-msg").await;
        assert!(msg.contains("401"), "{msg}");
        shot(&c, "laptop-wrong-key-401", LAPTOP.0).await;

        // The right key, then a sweep over two azimuths that waits for the sample to be turned.
        click(&c, "#key-set").await;
        give_key(&c, KEY).await;
        fill(&c, "#sample-form input[name=name]", "Al-turn").await;
        click(&c, "#sample-form button[type=submit]").await;
        until(&c, 10, "the sample is offered", "[...document.querySelectorAll('#sweep-form select[name=sample] option')].some(o => o.textContent.includes('Al-turn'))").await;
        fill(&c, "#sweep-form input[name=theta_l_from_deg]", "-30").await;
        fill(&c, "#sweep-form input[name=theta_l_to_deg]", "-20").await;
        fill(&c, "#sweep-form input[name=fine_step_deg]", "5").await;
        fill(&c, "#sweep-form input[name=coarse_step_deg]", "5").await;
        fill(&c, "#sweep-form input[name=azimuths_deg]", "0, 90").await;
        click(&c, "#sweep-form button[type=submit]").await;
        until(&c, 10, "the sweep is queued", "document.querySelector('#sweep-form .msg').textContent.includes('queued as job')").await;
        let prompt = until(&c, 90, "the operator prompt shows", "!document.querySelector('#operator').hidden && document.querySelector('#operator').textContent").await;
        let prompt = prompt.as_str().unwrap().to_string();
        assert!(prompt.contains("turn the sample to 90°, then resume"), "{prompt}");
        assert!(text(&c, "#sweep-state").await.contains("paused"));
        let eta = text(&c, "#running .eta").await;
        assert!(eta.contains("waiting for the operator"), "{eta}");
        let stale = text(&c, "#inst-msg").await;
        assert!(!stale.contains("401"), "the old key's 401 is cleared: {stale}");
        shot(&c, "tablet-operator-prompt", TABLET.0).await;
        shot(&c, "laptop-operator-prompt", LAPTOP.0).await;
        let before = c.execute("return Number(document.querySelector('#sweep-chart').dataset.points)", vec![]).await.unwrap().as_u64().unwrap();
        click(&c, "#operator button").await;
        until(&c, 90, "the sweep completes after the resume", "document.querySelector('#sweep-state').textContent.includes('completed')").await;
        let after = c.execute("return Number(document.querySelector('#sweep-chart').dataset.points)", vec![]).await.unwrap().as_u64().unwrap();
        assert_eq!(after, 2 * before, "both azimuths measured: {before} then {after}");
        assert!(document_hidden(&c, "#operator").await, "the prompt is gone");
        let legend = text(&c, "#sweep-chart .legend").await;
        assert!(legend.contains("azimuth 0°") && legend.contains("azimuth 90°"), "{legend}");
        srv.shutdown().await;
    })
    .await;
}

async fn document_hidden(c: &Client, css: &str) -> bool {
    c.execute(
        &format!("return document.querySelector('{css}').hidden"),
        vec![],
    )
    .await
    .unwrap()
    .as_bool()
    .unwrap()
}

/// A small GSF of the simulated surface (σ 0.2 µm, T 2 µm, as `[sim]` measures it): 48 lines of
/// 1024 points over 64 µm, so a drop through the page stays quick.
fn small_gsf(seed: u64) -> Vec<u8> {
    let (lines, points, length) = (48, 1024, 64.0);
    let rows = gonio::physics::synth::gaussian_profiles(0.2, 2.0, lines, points, length, seed);
    let ch = gonio::afm::Channel {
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
    gonio::afm::gsf::write(&mut out, &ch).unwrap();
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reads_behind_the_key_then_drop_two_scans_predict_calibrate_and_see_the_overlay() {
    let Some((chromium, chromedriver)) = browser() else {
        eprintln!("SKIPPED dashboard::results_flow: chromium and chromedriver are not installed");
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let profile = tempfile::tempdir().unwrap();
    let mut cfg = test_config(dir.path(), 0.05);
    // A LAN-facing daemon: reading needs the key too.
    cfg.api.read_only_open = Some(false);
    let srv = timeout(Duration::from_secs(60), server::start(cfg))
        .await
        .expect("server starts")
        .unwrap();
    let driver = start_driver(&chromedriver).await;
    let c = open_browser(&driver, &chromium, profile.path()).await;
    c.set_window_size(LAPTOP.0, LAPTOP.1).await.unwrap();
    let started = Instant::now();
    let cc = c.clone();
    let base = format!("http://{}", srv.addr);
    let outcome = tokio::spawn(async move {
        let c = cc;
        c.goto(&format!("{base}/")).await.unwrap();
        // The first read is refused; the page says so and asks for the key.
        until(&c, 20, "the read asks for the key", "document.querySelector('#key-dialog').open").await;
        let why = text(&c, "#key-why").await;
        assert!(why.contains("Reading needs the API key"), "{why}");
        fill(&c, "#key-input", KEY).await;
        click(&c, "#key-form button[type=submit]").await;
        until(&c, 20, "the page starts", "document.body.dataset.ready === 'true'").await;
        until(&c, 10, "the event stream is live with the key", "document.querySelector('#live').textContent.includes('live')").await;

        fill(&c, "#sample-form input[name=name]", "Al-drop").await;
        click(&c, "#sample-form button[type=submit]").await;
        until(&c, 10, "the sample is offered", "[...document.querySelectorAll('#upload-form select[name=sample] option')].some(o => o.textContent.includes('Al-drop'))").await;

        // Two scans dropped on the drop zone at once (a DataTransfer, as a drag from the desktop).
        let files: Vec<Value> = (1..=2).map(|s| json!(small_gsf(s))).collect();
        let listed = c.execute(
            "const [files] = arguments; const dt = new DataTransfer();
             files.forEach((bytes, i) => dt.items.add(new File([new Uint8Array(bytes)], `scan-${i + 1}.gsf`)));
             const d = document.querySelector('#drop');
             d.dispatchEvent(new DragEvent('dragover', { dataTransfer: dt, bubbles: true, cancelable: true }));
             d.dispatchEvent(new DragEvent('drop', { dataTransfer: dt, bubbles: true, cancelable: true }));
             return document.querySelector('#upload-list').textContent;",
            vec![json!(files)],
        ).await.unwrap();
        let listed = listed.as_str().unwrap().to_string();
        assert!(listed.contains("scan-1.gsf") && listed.contains("scan-2.gsf"), "{listed}");
        fill(&c, "#upload-form input[name=batch]", "tilt-a").await;
        click(&c, "#upload-form button[type=submit]").await;
        let msg = until(&c, 60, "the batch is stored", "(() => { const m = document.querySelector('#upload-form .msg'); return m.textContent.includes('stored') && m.textContent; })()").await;
        assert!(msg.as_str().unwrap().contains("“tilt-a”"), "{msg}");
        let batches = until(&c, 10, "the batch is listed", "(() => { const b = document.querySelector('#batches'); return b.textContent.includes('tilt-a') && b.textContent; })()").await;
        let batches = batches.as_str().unwrap().to_string();
        assert!(batches.contains("2 file(s)") && batches.contains("Rejected lines") && batches.contains("RMS height"), "{batches}");
        // RMS height of the batch against the surface it was made from (σ = 0.2 µm).
        let rms: f64 = c.execute(
            "const dd = [...document.querySelectorAll('#batches dt')].find(d => d.textContent === 'RMS height').nextElementSibling; return parseFloat(dd.textContent);",
            vec![],
        ).await.unwrap().as_f64().unwrap();
        assert!((rms - 0.2).abs() < 0.05, "RMS height {rms} µm, made with 0.2 µm");

        // A measured sweep and a prediction at the same angles, both from the forms.
        fill(&c, "#sweep-form input[name=theta_l_from_deg]", "-36").await;
        fill(&c, "#sweep-form input[name=theta_l_to_deg]", "-12").await;
        fill(&c, "#sweep-form input[name=fine_step_deg]", "2").await;
        fill(&c, "#sweep-form input[name=coarse_step_deg]", "2").await;
        click(&c, "#sweep-form button[type=submit]").await;
        until(&c, 10, "the sweep is queued", "document.querySelector('#sweep-form .msg').textContent.includes('queued as job')").await;
        fill(&c, "#pred-form input[name=from]", "-36").await;
        fill(&c, "#pred-form input[name=to]", "-12").await;
        fill(&c, "#pred-form input[name=step]", "2").await;
        click(&c, "#pred-form button[type=submit]").await;
        until(&c, 10, "the prediction is queued", "document.querySelector('#pred-form .msg').textContent.includes('queued as job')").await;
        until(&c, 180, "the prediction is done and offered", "[...document.querySelectorAll('#pred-pick option')].some(o => o.value)").await;
        until(&c, 20, "the predicted curve is drawn", "document.querySelector('#res-chart .legend') && document.querySelector('#res-chart .legend').textContent.includes('predicted')").await;
        until(&c, 120, "the sweep completes", "document.querySelector('#sweep-state').textContent.includes('completed')").await;
        until(&c, 20, "the sweep is offered as measured", "[...document.querySelectorAll('#meas-pick option')].some(o => o.value)").await;
        c.execute("const m = document.querySelector('#meas-pick'); m.value = [...m.options].find(o => o.value).value; m.dispatchEvent(new Event('change'));", vec![]).await.unwrap();
        until(&c, 20, "the measured points are drawn", "document.querySelector('#res-chart .legend').textContent.includes('measured')").await;
        // Calibrate with them: the overlay says how well they agree.
        click(&c, "#cal-form button[type=submit]").await;
        let info = until(&c, 30, "the overlay shows NRMSE and peak error", "(() => { const t = document.querySelector('#res-info').textContent; return t.includes('NRMSE') && t; })()").await;
        let info = info.as_str().unwrap().to_string();
        assert!(info.contains("peak error") && info.contains("calibration #"), "{info}");
        let legend = text(&c, "#res-chart .legend").await;
        assert!(legend.contains("predicted × G") && legend.contains("measured, sweep"), "{legend}");
        shot(&c, "laptop-results-overlay", LAPTOP.0).await;
        shot(&c, "tablet-results-overlay", TABLET.0).await;

        // The CSV link is the API's CSV of that prediction.
        let href = c.execute("return document.querySelector('#csv-link').href", vec![]).await.unwrap();
        let csv = reqwest::Client::new()
            .get(href.as_str().unwrap())
            .bearer_auth(KEY)
            .send()
            .await
            .unwrap();
        assert!(csv.status().is_success());
        let csv = csv.text().await.unwrap();
        assert!(csv.lines().count() >= 13, "one row per angle: {csv}");
        srv.shutdown().await;
    })
    .await;
    let _ = c.close().await;
    drop(driver);
    println!(
        "dashboard::results_flow: {:.1} s in the browser",
        started.elapsed().as_secs_f64()
    );
    if let Err(e) = outcome {
        std::panic::resume_unwind(e.into_panic());
    }
}

/// The event stream over plain HTTP, as a lab script would read it: a home of the stage is
/// announced as `job_state` messages (queued, running, succeeded) and an `instrument` message.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_event_stream_announces_a_home_over_http() {
    let dir = tempfile::tempdir().unwrap();
    let srv = timeout(
        Duration::from_secs(60),
        server::start(test_config(dir.path(), 0.05)),
    )
    .await
    .expect("server starts")
    .unwrap();
    let base = format!("http://{}", srv.addr);
    let http = reqwest::Client::new();
    let mut stream = http
        .get(format!("{base}/api/v1/events"))
        .header("Accept", "text/event-stream")
        .send()
        .await
        .unwrap();
    assert_eq!(stream.status(), 200);
    let ct = stream.headers()["content-type"]
        .to_str()
        .unwrap()
        .to_string();
    assert!(ct.starts_with("text/event-stream"), "{ct}");
    let home = http
        .post(format!("{base}/api/v1/instrument/home"))
        .bearer_auth(KEY)
        .send()
        .await
        .unwrap();
    assert!(home.status().is_success(), "{}", home.status());
    let mut text = String::new();
    let deadline = Instant::now() + Duration::from_secs(30);
    while !(text.contains("\"to\":\"succeeded\"") && text.contains("event: instrument")) {
        let left = deadline.saturating_duration_since(Instant::now());
        match timeout(left, stream.chunk()).await {
            Ok(Ok(Some(b))) => text.push_str(&String::from_utf8_lossy(&b)),
            other => panic!("the stream ended or stalled ({other:?}); so far:\n{text}"),
        }
    }
    let states: Vec<&str> = text
        .lines()
        .filter(|l| l.starts_with("data:") && l.contains("\"type\":\"job_state\""))
        .collect();
    assert!(states.len() >= 2, "{text}");
    for l in &states {
        let v: Value = serde_json::from_str(l.trim_start_matches("data:").trim()).unwrap();
        assert_eq!(v["kind"], "home", "{v}");
    }
    drop(stream);
    srv.shutdown().await;
}
