//! Integration tests: motor. The real driver (codec, transport, actor) against the emulator on
//! a pseudo-terminal, the `gonio motor` binary against the emulator, and (behind
//! `GONIO_TDC001_PORT`) a real TDC001.

use gonio::instrument::motor::codec::id;
use gonio::instrument::motor::emulator::{Emulator, EmulatorConfig, EmulatorHandle, Fault};
use gonio::instrument::motor::{LinkState, MotorConfig, MotorError, MotorHandle, Timeouts};
use std::future::Future;
use std::time::Duration;

const CPD: f64 = 1638.4;

/// Every test body runs under this bound so nothing can hang.
async fn bounded<T>(secs: u64, f: impl Future<Output = T>) -> T {
    tokio::time::timeout(Duration::from_secs(secs), f)
        .await
        .expect("test exceeded its time bound")
}

/// Motion 20× faster than real time, status updates every 20 ms.
fn fast_emulator() -> EmulatorConfig {
    EmulatorConfig {
        time_scale: 20.0,
        status_interval: Duration::from_millis(20),
        ..EmulatorConfig::default()
    }
}

/// Short timeouts so fault tests end quickly; velocities as on the bench.
fn driver_config() -> MotorConfig {
    MotorConfig {
        velocity_deg_s: 10.0,
        acceleration_deg_s2: 20.0,
        home_velocity_deg_s: 10.0,
        forbidden_deg: vec![(120.0, 140.0)],
        timeouts: Timeouts {
            reply_s: 0.25,
            attempts: 3,
            home_s: 5.0,
            move_factor: 1.5,
            move_margin_s: 1.0,
            stop_s: 2.0,
            keepalive_s: 0.1,
            status_stale_s: 0.3,
            reconnect_min_s: 0.05,
            reconnect_max_s: 0.4,
            ..Timeouts::default()
        },
        ..MotorConfig::default()
    }
}

async fn connect(emu: &EmulatorHandle) -> MotorHandle {
    MotorHandle::connect(emu.pty_path().to_str().unwrap(), driver_config())
        .await
        .expect("connect to the emulator")
}

async fn connected_and_homed(emu: &EmulatorHandle) -> MotorHandle {
    let m = connect(emu).await;
    let s = m.home().await.expect("home");
    assert!(s.homed);
    m
}

fn counts(deg: f64) -> i32 {
    (deg * CPD).round() as i32
}

/// Polls `cond` every 10 ms (the caller bounds the wait).
async fn until(mut cond: impl FnMut() -> bool) {
    while !cond() {
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

#[tokio::test]
async fn identify_reports_serial_model_and_firmware() {
    let emu = Emulator::spawn(EmulatorConfig {
        serial: 83_123_456,
        firmware: (2, 1, 9),
        ..fast_emulator()
    })
    .unwrap();
    bounded(10, async {
        let m = connect(&emu).await;
        let info = m.identify().await.unwrap();
        assert_eq!(info.serial, 83_123_456);
        assert_eq!(info.model, "TDC001");
        assert_eq!(info.firmware, "2.1.9");
        assert_eq!(info.channels, 1);
        assert_eq!(m.info(), &info);
    })
    .await;
}

#[tokio::test]
async fn replies_with_source_zero_are_accepted() {
    let emu = Emulator::spawn(EmulatorConfig {
        source_address: 0x00,
        ..fast_emulator()
    })
    .unwrap();
    bounded(10, async {
        let m = connect(&emu).await;
        assert_eq!(m.identify().await.unwrap().model, "TDC001");
        assert!(m.home().await.unwrap().homed);
    })
    .await;
}

#[tokio::test]
async fn home_then_absolute_moves_land_on_exact_counts() {
    let emu = Emulator::spawn(fast_emulator()).unwrap();
    bounded(30, async {
        let m = connect(&emu).await;
        assert!(!m.last_status().unwrap().homed);
        let s = m.home().await.unwrap();
        assert!(s.homed && !s.moving);
        assert_eq!(s.position_counts, 0);
        // Homing went back 37° to the switch on the physical stage.
        assert!(emu.physical_deg().abs() < 1e-9);
        for deg in [10.0, -25.5, 90.0, 0.001, 117.25, -170.0, 0.0] {
            let s = m.move_to(deg).await.unwrap();
            assert_eq!(
                s.position_counts,
                counts(deg),
                "driver's view after move to {deg}"
            );
            assert_eq!(
                emu.position_counts(),
                counts(deg),
                "emulator counter after move to {deg}"
            );
            assert!(!s.moving);
            assert!((emu.position_deg() - deg).abs() <= 0.5 / CPD);
        }
        let s = m.status().await.unwrap();
        assert_eq!(s.position_counts, 0);
    })
    .await;
}

#[tokio::test]
async fn moves_outside_limits_or_through_forbidden_ranges_are_refused_before_sending() {
    let emu = Emulator::spawn(fast_emulator()).unwrap();
    bounded(20, async {
        let m = connect(&emu).await;
        assert!(matches!(m.move_to(10.0).await, Err(MotorError::NotHomed)));
        m.home().await.unwrap();
        let before = emu.stats().moves_started;
        assert!(matches!(
            m.move_to(181.0).await,
            Err(MotorError::SoftLimit { .. })
        ));
        assert!(matches!(
            m.move_to(-180.5).await,
            Err(MotorError::SoftLimit { .. })
        ));
        assert!(matches!(
            m.move_to(f64::NAN).await,
            Err(MotorError::BadTarget { .. })
        ));
        // Forbidden (120, 140): stopping inside and passing through are both refused.
        assert!(matches!(
            m.move_to(130.0).await,
            Err(MotorError::Forbidden { .. })
        ));
        let e = m.move_to(150.0).await.unwrap_err();
        assert!(
            matches!(
                e,
                MotorError::Forbidden {
                    range_deg: (120.0, 140.0),
                    ..
                }
            ),
            "{e}"
        );
        assert_eq!(
            emu.stats().moves_started,
            before,
            "a refused move reached the controller"
        );
        assert_eq!(emu.position_counts(), 0);
        // Up to the edge is fine.
        m.move_to(119.0).await.unwrap();
        assert_eq!(emu.position_counts(), counts(119.0));
    })
    .await;
}

#[tokio::test]
async fn stop_mid_move_interrupts_the_move_and_leaves_the_stage_at_rest() {
    // Real-time motion so the move is surely in progress when stop arrives.
    let emu = Emulator::spawn(EmulatorConfig {
        time_scale: 1.0,
        ..fast_emulator()
    })
    .unwrap();
    bounded(20, async {
        // Homing in real time would take seconds; this test needs no homed counter.
        let m = MotorHandle::connect(
            emu.pty_path().to_str().unwrap(),
            MotorConfig {
                require_homed: false,
                ..driver_config()
            },
        )
        .await
        .unwrap();
        let mover = m.clone();
        let task = tokio::spawn(async move { mover.move_to(100.0).await });
        until(|| emu.position_deg() > 2.0).await;
        let s = m.stop().await.unwrap();
        assert!(!s.moving);
        let moved = task.await.unwrap();
        assert!(
            matches!(moved, Err(MotorError::Interrupted { .. })),
            "{moved:?}"
        );
        let at = emu.position_counts();
        assert_eq!(s.position_counts, at);
        assert!(at > counts(2.0) && at < counts(100.0), "stopped at {at}");
        assert!(!emu.is_moving());
        // Still usable afterwards.
        let s = m.move_to(1.0).await.unwrap();
        assert_eq!(s.position_counts, counts(1.0));
    })
    .await;
}

#[tokio::test]
async fn the_port_is_exclusive_to_one_driver() {
    let emu = Emulator::spawn(fast_emulator()).unwrap();
    bounded(10, async {
        let m = connect(&emu).await;
        let e = MotorHandle::connect(emu.pty_path().to_str().unwrap(), driver_config())
            .await
            .unwrap_err();
        assert!(e.to_string().contains("cannot open serial port"), "{e}");
        drop(m);
        // Once the first driver is gone its port is free again (the actor closes it).
        let mut reopened = None;
        for _ in 0..50 {
            match MotorHandle::connect(emu.pty_path().to_str().unwrap(), driver_config()).await {
                Ok(m) => {
                    reopened = Some(m);
                    break;
                }
                Err(_) => tokio::time::sleep(Duration::from_millis(20)).await,
            }
        }
        assert!(
            reopened.is_some(),
            "port not released after the handle was dropped"
        );
    })
    .await;
}

#[tokio::test]
async fn keepalive_violation_is_detected_and_updates_are_restarted() {
    let emu = Emulator::spawn(EmulatorConfig {
        keepalive_limit: 10,
        ..fast_emulator()
    })
    .unwrap();
    bounded(20, async {
        let m = connect(&emu).await;
        // The controller ignores the host's ACKs: after 10 updates (0.2 s) it falls silent.
        emu.inject(Fault::IgnoreAcks { count: u32::MAX });
        until(|| emu.stats().updates_suppressed).await;
        let silent_at = emu.stats().status_updates_sent;
        // The driver notices the silence and restarts the updates.
        until(|| emu.stats().status_updates_sent > silent_at + 3).await;
        emu.inject(Fault::Clear);
        tokio::time::sleep(Duration::from_millis(300)).await;
        let before = m.last_status().unwrap().at;
        until(|| m.last_status().unwrap().at > before).await;
        assert!(m.status().await.is_ok());
        assert_eq!(m.link_state(), LinkState::Connected);
    })
    .await;
}

#[tokio::test]
async fn lost_or_mangled_replies_are_retried() {
    let emu = Emulator::spawn(fast_emulator()).unwrap();
    bounded(20, async {
        let m = connect(&emu).await;
        let faults = [
            Fault::NoReply { count: 1 },
            Fault::DropFrames {
                only: Some(id::HW_GET_INFO),
                count: 2,
            },
            Fault::Corrupt {
                only: Some(id::HW_GET_INFO),
                count: 1,
            },
            Fault::DropBytes {
                only: Some(id::HW_GET_INFO),
                count: 1,
            },
        ];
        for fault in faults {
            emu.inject(fault.clone());
            let info = m
                .identify()
                .await
                .unwrap_or_else(|e| panic!("{fault:?}: {e}"));
            assert_eq!(info.model, "TDC001");
        }
        // Status frames losing their first byte (garbage in the stream) while we ask.
        emu.inject(Fault::DropBytes {
            only: Some(id::MOT_GET_DCSTATUSUPDATE),
            count: 4,
        });
        m.status().await.unwrap();
    })
    .await;
}

#[tokio::test]
async fn a_controller_that_never_answers_gives_no_reply_within_the_bound() {
    let emu = Emulator::spawn(fast_emulator()).unwrap();
    bounded(20, async {
        let m = connect(&emu).await;
        emu.inject(Fault::NoReply { count: 3 });
        let t0 = std::time::Instant::now();
        let e = m.identify().await.unwrap_err();
        assert!(
            matches!(
                e,
                MotorError::NoReply {
                    attempts: 3,
                    command: "identify",
                    ..
                }
            ),
            "{e}"
        );
        // 3 attempts × 0.25 s, plus housekeeping granularity.
        assert!(t0.elapsed() < Duration::from_secs(5));
        assert_eq!(m.identify().await.unwrap().model, "TDC001");
    })
    .await;
}

#[tokio::test]
async fn duplicated_frames_are_not_mistaken_for_later_replies() {
    let emu = Emulator::spawn(fast_emulator()).unwrap();
    bounded(30, async {
        let m = connected_and_homed(&emu).await;
        // Every frame twice for a while: replies, completions, status updates.
        emu.inject(Fault::Duplicate {
            only: None,
            count: 400,
        });
        for deg in [5.0, -5.0, 20.0, 19.5] {
            let s = m.move_to(deg).await.unwrap();
            assert_eq!(s.position_counts, counts(deg));
            assert_eq!(emu.position_counts(), counts(deg));
            assert_eq!(m.identify().await.unwrap().serial, 83_000_001);
            let st = m.status().await.unwrap();
            assert_eq!(st.position_counts, counts(deg));
        }
    })
    .await;
}

#[tokio::test]
async fn lost_move_completed_times_out_then_a_retry_succeeds() {
    let emu = Emulator::spawn(fast_emulator()).unwrap();
    bounded(20, async {
        let m = connected_and_homed(&emu).await;
        emu.inject(Fault::DropFrames {
            only: Some(id::MOT_MOVE_COMPLETED),
            count: 1,
        });
        let t0 = std::time::Instant::now();
        let e = m.move_to(10.0).await.unwrap_err();
        assert!(
            matches!(
                e,
                MotorError::Timeout {
                    command: "move_to",
                    ..
                }
            ),
            "{e}"
        );
        // 10° at 10°/s, 20°/s²: 1.5 s × 1.5 + 1 s margin.
        let took = t0.elapsed().as_secs_f64();
        assert!((3.0..8.0).contains(&took), "timed out after {took} s");
        // The stage did arrive; asking again is confirmed at once.
        let s = m.move_to(10.0).await.unwrap();
        assert_eq!(s.position_counts, counts(10.0));
    })
    .await;
}

#[tokio::test]
async fn stalled_motion_times_out_and_the_stage_is_stopped() {
    let emu = Emulator::spawn(fast_emulator()).unwrap();
    bounded(30, async {
        let cfg = MotorConfig {
            timeouts: Timeouts {
                home_s: 2.0,
                ..driver_config().timeouts
            },
            ..driver_config()
        };
        let m = MotorHandle::connect(emu.pty_path().to_str().unwrap(), cfg)
            .await
            .unwrap();
        m.home().await.unwrap();
        // 5° at 10°/s, 20°/s²: 1 s of motion, so the timeout is 1.5 s + 1 s margin.
        emu.inject(Fault::Stall);
        let t0 = std::time::Instant::now();
        let e = m.move_to(5.0).await.unwrap_err();
        let took = t0.elapsed().as_secs_f64();
        assert!((2.5..6.0).contains(&took), "timed out after {took} s");
        assert!(
            matches!(
                e,
                MotorError::Timeout {
                    command: "move_to",
                    ..
                }
            ),
            "{e}"
        );
        // The driver sent a stop after the timeout.
        until(|| !emu.is_moving()).await;
        let s = m.move_to(5.0).await.unwrap();
        assert_eq!(s.position_counts, counts(5.0));
        // HOMED never arriving.
        emu.inject(Fault::Stall);
        let e = m.home().await.unwrap_err();
        assert!(
            matches!(
                e,
                MotorError::Timeout {
                    command: "home",
                    ..
                }
            ),
            "{e}"
        );
        until(|| !emu.is_moving()).await;
        assert!(m.home().await.unwrap().homed);
    })
    .await;
}

#[tokio::test]
async fn a_lost_move_stopped_is_confirmed_by_status_or_ends_in_a_typed_error() {
    let emu = Emulator::spawn(fast_emulator()).unwrap();
    bounded(20, async {
        let mut m = connected_and_homed(&emu).await;
        emu.inject(Fault::DropFrames {
            only: Some(id::MOT_MOVE_STOPPED),
            count: 1,
        });
        // At rest: the status updates after the stop confirm it once MOVE_STOPPED is overdue.
        let s = m.stop().await.unwrap();
        assert!(!s.moving);
        // With the status frames gone as well nothing confirms the stop, and the silence makes
        // the driver declare the link dead (4 × status_stale_s is shorter than the stop timeout).
        emu.inject(Fault::DropFrames {
            only: Some(id::MOT_MOVE_STOPPED),
            count: 1,
        });
        emu.inject(Fault::DropFrames {
            only: Some(id::MOT_GET_DCSTATUSUPDATE),
            count: 100_000,
        });
        let e = m.stop().await.unwrap_err();
        assert!(matches!(e, MotorError::Disconnected { .. }), "{e}");
        emu.inject(Fault::Clear);
        m.wait_for_link(LinkState::Connected).await.unwrap();
        assert!(!m.status().await.unwrap().moving);
    })
    .await;
}

#[tokio::test]
async fn limit_switch_ends_a_move_with_a_typed_error() {
    // Physical 37° at power-up; the forward switch at 60° physical = 23° after homing.
    let emu = Emulator::spawn(EmulatorConfig {
        hard_limits_deg: Some((-30.0, 60.0)),
        ..fast_emulator()
    })
    .unwrap();
    bounded(20, async {
        let m = connected_and_homed(&emu).await;
        let e = m.move_to(90.0).await.unwrap_err();
        match e {
            MotorError::LimitSwitch { position_deg, .. } => {
                assert!((position_deg - 60.0).abs() < 0.01)
            }
            other => panic!("expected a limit switch error, got {other}"),
        }
        let s = m.move_to(10.0).await.unwrap();
        assert_eq!(s.position_counts, counts(10.0));
    })
    .await;
}

#[tokio::test]
async fn unplug_fails_commands_then_the_driver_reconnects() {
    let emu = Emulator::spawn(fast_emulator()).unwrap();
    bounded(30, async {
        let mut m = connected_and_homed(&emu).await;
        m.move_to(12.0).await.unwrap();
        emu.unplug();
        m.wait_for_link(LinkState::Reconnecting).await.unwrap();
        let e = m.status().await.unwrap_err();
        assert!(matches!(e, MotorError::Disconnected { .. }), "{e}");
        let e = m.move_to(5.0).await.unwrap_err();
        assert!(matches!(e, MotorError::Disconnected { .. }), "{e}");
        tokio::time::sleep(Duration::from_millis(300)).await;
        emu.replug().unwrap();
        m.wait_for_link(LinkState::Connected).await.unwrap();
        // The controller kept its state across the unplug.
        let s = m.status().await.unwrap();
        assert!(s.homed);
        assert_eq!(s.position_counts, counts(12.0));
        let s = m.move_to(-3.0).await.unwrap();
        assert_eq!(s.position_counts, counts(-3.0));
    })
    .await;
}

#[tokio::test]
async fn a_hung_controller_is_declared_dead_and_reconnected_when_it_answers_again() {
    let emu = Emulator::spawn(fast_emulator()).unwrap();
    bounded(30, async {
        let mut m = connected_and_homed(&emu).await;
        m.move_to(7.0).await.unwrap();
        emu.inject(Fault::Hang);
        // Nothing arrives for 4 × status_stale_s (1.2 s): the link is declared dead.
        m.wait_for_link(LinkState::Reconnecting).await.unwrap();
        let e = m.identify().await.unwrap_err();
        assert!(matches!(e, MotorError::Disconnected { .. }), "{e}");
        // Reconnect attempts fail while it stays silent, and succeed once it answers.
        tokio::time::sleep(Duration::from_millis(500)).await;
        assert_eq!(m.link_state(), LinkState::Reconnecting);
        emu.inject(Fault::Clear);
        m.wait_for_link(LinkState::Connected).await.unwrap();
        let s = m.status().await.unwrap();
        assert_eq!(s.position_counts, counts(7.0));
        assert!(s.homed);
    })
    .await;
}

#[tokio::test]
async fn unplug_during_a_move_ends_it_with_disconnected() {
    let emu = Emulator::spawn(EmulatorConfig {
        time_scale: 1.0,
        ..fast_emulator()
    })
    .unwrap();
    bounded(20, async {
        let m = connect(&emu).await;
        assert!(m.home().await.is_ok());
        let mover = m.clone();
        let task = tokio::spawn(async move { mover.move_to(-150.0).await });
        until(|| emu.is_moving()).await;
        emu.unplug();
        let r = task.await.unwrap();
        assert!(matches!(r, Err(MotorError::Disconnected { .. })), "{r:?}");
    })
    .await;
}

#[test]
fn emulator_runs_without_a_runtime_and_answers_the_raw_protocol() {
    use gonio::instrument::motor::codec::{Frame, FrameBuffer, Message, Side, encode};
    use std::io::{Read, Write};
    let emu = Emulator::spawn(fast_emulator()).unwrap();
    let mut port = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .open(emu.pty_path())
        .unwrap();
    // The slave side is already raw; no termios needed for this check.
    port.write_all(&encode(&Frame::to_controller(Message::HwReqInfo)))
        .unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let mut fb = FrameBuffer::new(Side::Host);
        let mut buf = [0u8; 128];
        loop {
            let n = port.read(&mut buf).unwrap_or(0);
            if n == 0 {
                return;
            }
            fb.extend(&buf[..n]);
            if let Some(f) = fb.next_frame() {
                let _ = tx.send(f);
                return;
            }
        }
    });
    let frame = rx
        .recv_timeout(Duration::from_secs(5))
        .expect("no reply from the emulator");
    assert!(matches!(frame.msg, Message::HwGetInfo(_)));
    assert_eq!(frame.src, 0x50);
}

/// Runs `gonio motor --port <pty> ARGS…` with a time bound.
fn gonio_motor(emu: &EmulatorHandle, args: &[&str]) -> std::process::Output {
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_gonio"))
        .arg("motor")
        .arg("--port")
        .arg(emu.pty_path())
        .args(args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let deadline = std::time::Instant::now() + Duration::from_secs(20);
    loop {
        if child.try_wait().unwrap().is_some() {
            return child.wait_with_output().unwrap();
        }
        if std::time::Instant::now() > deadline {
            let _ = child.kill();
            panic!("gonio motor {args:?} did not finish within 20 s");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn cli_bench_commands_against_the_emulator() {
    let emu = Emulator::spawn(EmulatorConfig {
        time_scale: 50.0,
        ..fast_emulator()
    })
    .unwrap();
    let text = |o: &std::process::Output| {
        format!(
            "{}{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        )
    };

    let out = gonio_motor(&emu, &["identify"]);
    assert!(out.status.success(), "{}", text(&out));
    assert!(
        text(&out).contains("TDC001 serial 83000001 firmware 2.0.7"),
        "{}",
        text(&out)
    );

    let out = gonio_motor(&emu, &["move", "5"]);
    assert!(!out.status.success(), "move before home must fail");
    assert!(text(&out).contains("not homed"), "{}", text(&out));

    let out = gonio_motor(&emu, &["home"]);
    assert!(out.status.success(), "{}", text(&out));
    assert!(emu.is_homed());

    let out = gonio_motor(&emu, &["move", "-12.5"]);
    assert!(out.status.success(), "{}", text(&out));
    assert_eq!(emu.position_counts(), counts(-12.5));

    let out = gonio_motor(&emu, &["--soft-max", "370", "move", "360"]);
    assert!(out.status.success(), "{}", text(&out));
    assert_eq!(emu.position_counts(), counts(360.0));

    let out = gonio_motor(&emu, &["move", "200"]);
    assert!(!out.status.success());
    assert!(text(&out).contains("soft limits"), "{}", text(&out));

    let out = gonio_motor(&emu, &["--json", "status"]);
    assert!(out.status.success(), "{}", text(&out));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["position_counts"], counts(360.0));
    assert_eq!(v["homed"], true);

    let out = gonio_motor(&emu, &["stop"]);
    assert!(out.status.success(), "{}", text(&out));
    assert!(text(&out).contains("at rest"), "{}", text(&out));

    // A controller that ignores everything: clear error, non-zero exit, within the bound.
    emu.inject(Fault::NoReply { count: 1000 });
    let out = gonio_motor(&emu, &["identify"]);
    assert!(!out.status.success());
    assert!(text(&out).contains("no reply"), "{}", text(&out));
    emu.inject(Fault::Clear);

    let out = std::process::Command::new(env!("CARGO_BIN_EXE_gonio"))
        .args(["motor", "--port", "/nonexistent/ttyUSB9", "status"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        text(&out).contains("/nonexistent/ttyUSB9"),
        "{}",
        text(&out)
    );
}

/// A real TDC001 + CR1-Z7: set `GONIO_TDC001_PORT=/dev/ttyUSB0` (the stage will home and move
/// by 10°).
#[tokio::test]
async fn hardware_tdc001_identify_home_and_move() {
    let Ok(port) = std::env::var("GONIO_TDC001_PORT") else {
        eprintln!("skipped: set GONIO_TDC001_PORT to run against a real TDC001");
        return;
    };
    bounded(300, async {
        let m = MotorHandle::connect(&port, MotorConfig::default())
            .await
            .unwrap();
        let info = m.identify().await.unwrap();
        assert!(info.model.starts_with("TDC"), "{info:?}");
        assert!(m.home().await.unwrap().homed);
        let s = m.move_to(10.0).await.unwrap();
        assert_eq!(
            s.position_counts,
            MotorConfig::default().scaling().deg_to_counts(10.0)
        );
        let s = m.move_to(0.0).await.unwrap();
        assert_eq!(s.position_counts, 0);
    })
    .await;
}

#[test]
fn handles_can_be_shared_across_threads() {
    fn send_sync<T: Send + Sync + 'static>() {}
    send_sync::<MotorHandle>();
    send_sync::<EmulatorHandle>();
}

#[test]
fn cli_emulate_motor_prints_a_port_the_driver_can_use_and_stops_on_ctrl_c() {
    use std::io::BufRead;
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_gonio"))
        .args([
            "emulate-motor",
            "--time-scale",
            "50",
            "--status-interval-ms",
            "20",
        ])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let pid = nix::unistd::Pid::from_raw(child.id() as i32);
    let stdout = child.stdout.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let mut line = String::new();
        let _ = std::io::BufReader::new(stdout).read_line(&mut line);
        let _ = tx.send(line);
    });
    let path = match rx.recv_timeout(Duration::from_secs(10)) {
        Ok(line) => line.trim().to_string(),
        Err(_) => {
            let _ = child.kill();
            panic!("gonio emulate-motor printed no path");
        }
    };
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_gonio"))
        .args(["motor", "--port", &path, "identify"])
        .output()
        .unwrap();
    let _ = nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGINT);
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if std::time::Instant::now() > deadline {
            let _ = child.kill();
            panic!("gonio emulate-motor did not stop on SIGINT");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("TDC001"));
    assert!(status.success(), "emulate-motor exited with {status}");
    assert!(
        !std::path::Path::new(&path).exists(),
        "the PTY link outlived the emulator"
    );
}

#[test]
fn cli_motor_list_needs_no_port_and_the_others_say_where_to_find_one() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_gonio"))
        .args(["motor", "--json", "list"])
        .env_remove("GONIO_MOTOR_PORT")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // Whatever this machine has: a JSON array of ports whose device nodes exist.
    let ports: Vec<serde_json::Value> = serde_json::from_slice(&out.stdout).unwrap();
    for p in &ports {
        let path = p["port"].as_str().unwrap();
        assert!(std::path::Path::new(path).exists(), "{p}");
        assert_eq!(p["tdc001"], p["vid"] == "0403" && p["pid"] == "faf0", "{p}");
    }
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_gonio"))
        .args(["motor", "status"])
        .env_remove("GONIO_MOTOR_PORT")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--port") && err.contains("gonio motor list"),
        "{err}"
    );
}
