//! A TDC001 + CR1-Z7 emulator that speaks the APT protocol on a pseudo-terminal, so tests and
//! the daemon's `--sim` mode drive the real codec, transport and actor.
//!
//! Core types: [`Emulator::spawn`] opens a PTY (`openpty`, raw mode), publishes its slave side
//! under a stable symlink ([`EmulatorHandle::pty_path`], like `/dev/serial/by-id`) and runs the
//! simulation on its own thread with a private single-threaded tokio runtime, so it works
//! inside and outside a caller's runtime. [`EmulatorHandle`] reads the simulated angle
//! ([`EmulatorHandle::position_deg`], what the simulated camera looks at), injects [`Fault`]s
//! and unplugs / replugs the "USB cable" (the symlink disappears and comes back pointing at a
//! new PTY, as a re-enumerated FTDI device would).
//!
//! Simulation: the position counter moves along a trapezoidal profile (acceleration and cruise
//! velocity from the last MOT_SET_VELPARAMS) integrated in simulated time, which runs
//! `time_scale` times faster than the wall clock. Homing runs in reverse at the homing velocity
//! to the home switch (every 360° of the physical angle) and zeroes the counter. Optional
//! limit switches stop a move with MOVE_STOPPED and the limit bit. Status updates go out every
//! `status_interval` of wall time after HW_START_UPDATEMSGS, and stop after `keepalive_limit`
//! updates without an ACK_DCSTATUSUPDATE, as on the real controller.
//!
//! Two field failures are reproduced at power-up: the velocity parameters are stale so that
//! moves go the wrong way until the host sets them, and the home velocity is 0 so that homing
//! never ends until the host sets the homing parameters.

use super::codec::{
    self, DcStatus, Frame, FrameBuffer, HomeParams, HwInfoPayload, Message, Side, StopMode,
    VelParams, encode, status_bits,
};
use super::config::Scaling;
use std::fs::File;
use std::io::{self, Read, Write};
use std::os::fd::OwnedFd;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};
use tokio::io::Interest;
use tokio::io::unix::AsyncFd;
use tokio::sync::mpsc;

/// Wall-clock period of the simulation loop.
const TICK: Duration = Duration::from_millis(5);
/// Integration step in simulated time, s.
const SUBSTEP_S: f64 = 0.000_5;

/// Settings of the emulated controller and stage.
#[derive(Debug, Clone)]
pub struct EmulatorConfig {
    /// Encoder counts per degree of the emulated stage.
    pub counts_per_degree: f64,
    /// Simulated seconds per wall second (motion only; status cadence stays in wall time).
    pub time_scale: f64,
    /// Wall time between status updates (the TDC001 sends 10 per second).
    pub status_interval: Duration,
    /// Updates sent without an ACK_DCSTATUSUPDATE before the controller stops sending them.
    pub keepalive_limit: u32,
    /// Physical angle of the stage above the home switch at power-up, degrees.
    pub start_angle_deg: f64,
    /// Limit switches (reverse, forward) on the physical angle, degrees; None for a free
    /// rotation stage.
    pub hard_limits_deg: Option<(f64, f64)>,
    pub serial: u32,
    /// (major, interim, minor).
    pub firmware: (u8, u8, u8),
    /// Source address of the controller's frames (0x50; some units send 0x00).
    pub source_address: u8,
    /// Where to publish the PTY; None for a fresh temporary directory.
    pub link_path: Option<PathBuf>,
}

impl Default for EmulatorConfig {
    fn default() -> Self {
        EmulatorConfig {
            counts_per_degree: 1638.4,
            time_scale: 1.0,
            status_interval: Duration::from_millis(100),
            keepalive_limit: 50,
            start_angle_deg: 37.0,
            hard_limits_deg: None,
            serial: 83_000_001,
            firmware: (2, 0, 7),
            source_address: codec::CONTROLLER,
            link_path: None,
        }
    }
}

/// Faults to inject. Wire faults apply to the next `count` outgoing frames with message id
/// `only` (any message when None).
#[derive(Debug, Clone, PartialEq)]
pub enum Fault {
    /// The frames are not sent at all.
    DropFrames { only: Option<u16>, count: u32 },
    /// The frames lose their first byte; the rest reaches the host as garbage.
    DropBytes { only: Option<u16>, count: u32 },
    /// The frames are sent twice.
    Duplicate { only: Option<u16>, count: u32 },
    /// The frames' message id is flipped (a noise burst on the header).
    Corrupt { only: Option<u16>, count: u32 },
    /// The next `count` commands from the host (keep-alive ACKs aside) are ignored.
    NoReply { count: u32 },
    /// The next `count` keep-alive ACKs are ignored (the host seems to violate the rule).
    IgnoreAcks { count: u32 },
    /// The current or next motion freezes: no MOVE_COMPLETED / MOVE_HOMED until a stop.
    Stall,
    /// The controller's firmware hangs: it neither answers nor sends anything (the motion in
    /// progress runs on) until [`Fault::Clear`].
    Hang,
    /// Disarms every fault.
    Clear,
}

/// Counters for tests and logs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct EmulatorStats {
    pub frames_received: u64,
    pub garbage_bytes_received: u64,
    pub status_updates_sent: u64,
    pub acks_received: u64,
    /// True while updates are held back for lack of ACKs.
    pub updates_suppressed: bool,
    pub moves_started: u64,
    /// Frames not written because nobody read the PTY and its buffer was full.
    pub overflowed_frames: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum WireFaultKind {
    Drop,
    DropBytes,
    Duplicate,
    Corrupt,
}

#[derive(Debug, Clone)]
struct WireFault {
    kind: WireFaultKind,
    only: Option<u16>,
    remaining: u32,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Activity {
    Idle,
    Moving { target: f64 },
    Homing { target: f64 },
    Stopping,
}

/// The simulated controller and stage. Positions in counts, times in simulated seconds.
#[derive(Debug)]
struct Sim {
    cfg: EmulatorConfig,
    scaling: Scaling,
    /// Position counter, counts (fractional while moving).
    pos: f64,
    /// Velocity, counts/s, signed.
    vel: f64,
    /// Physical counts = pos + offset; the home switch sits at every multiple of 360°.
    offset: f64,
    activity: Activity,
    enabled: bool,
    homed: bool,
    limit_flags: u32,
    vel_params: VelParams,
    vel_params_set: bool,
    home_params: HomeParams,
    stalled: bool,
    stall_armed: bool,
    hung: bool,
    updates_on: bool,
    unacked: u32,
    next_status_at: Instant,
    faults: Vec<WireFault>,
    no_reply: u32,
    ignore_acks: u32,
    stats: EmulatorStats,
    last_tick: Instant,
}

impl Sim {
    fn new(cfg: EmulatorConfig) -> Sim {
        let scaling = Scaling {
            counts_per_degree: cfg.counts_per_degree,
        };
        let now = Instant::now();
        Sim {
            offset: cfg.start_angle_deg * cfg.counts_per_degree,
            // Power-up parameters as found on controllers in the field: a velocity profile
            // from some earlier user, and a home velocity of 0.
            vel_params: VelParams {
                chan: 1,
                min_velocity: 0,
                acceleration: scaling.acceleration_to_apt(4.0),
                max_velocity: scaling.velocity_to_apt(2.0),
            },
            home_params: HomeParams {
                chan: 1,
                direction: 2,
                limit_switch: 1,
                velocity: 0,
                offset: 0,
            },
            scaling,
            cfg,
            pos: 0.0,
            vel: 0.0,
            activity: Activity::Idle,
            enabled: false,
            homed: false,
            limit_flags: 0,
            vel_params_set: false,
            stalled: false,
            stall_armed: false,
            hung: false,
            updates_on: false,
            unacked: 0,
            next_status_at: now,
            faults: Vec::new(),
            no_reply: 0,
            ignore_acks: 0,
            stats: EmulatorStats::default(),
            last_tick: now,
        }
    }

    fn counts(&self) -> i32 {
        self.pos
            .round()
            .clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32
    }

    fn status_word(&self) -> u32 {
        let mut s = self.limit_flags;
        if self.enabled {
            s |= status_bits::ENABLED;
        }
        if self.homed {
            s |= status_bits::HOMED;
        }
        match self.activity {
            Activity::Homing { .. } => s |= status_bits::HOMING,
            Activity::Idle => s |= status_bits::SETTLED,
            _ => {}
        }
        if self.activity != Activity::Idle {
            let forward = match self.activity {
                Activity::Moving { target } | Activity::Homing { target } => target >= self.pos,
                _ => self.vel >= 0.0,
            };
            s |= if forward {
                status_bits::MOVING_FORWARD
            } else {
                status_bits::MOVING_REVERSE
            };
        }
        s
    }

    fn dc_status(&self) -> DcStatus {
        DcStatus {
            chan: 1,
            position: self.counts(),
            // The emulator reports |velocity| in counts/s; the driver does not use it.
            velocity: self.vel.abs().min(f64::from(u16::MAX)) as u16,
            reserved: 0,
            status: self.status_word(),
        }
    }

    fn acceleration(&self) -> f64 {
        self.scaling
            .apt_to_acceleration(self.vel_params.acceleration)
            * self.scaling.counts_per_degree
    }

    fn cruise(&self) -> f64 {
        let apt = match self.activity {
            Activity::Homing { .. } => self.home_params.velocity,
            _ => self.vel_params.max_velocity,
        };
        self.scaling.apt_to_velocity(apt) * self.scaling.counts_per_degree
    }

    fn start_move(&mut self, target: f64) {
        if !self.enabled {
            return;
        }
        // Field failure: with stale velocity parameters the stage runs the wrong way.
        let target = if self.vel_params_set {
            target
        } else {
            2.0 * self.pos - target
        };
        self.stats.moves_started += 1;
        self.activity = Activity::Moving { target };
        self.stalled = std::mem::take(&mut self.stall_armed);
    }

    fn start_home(&mut self) {
        if !self.enabled {
            return;
        }
        let turn = 360.0 * self.scaling.counts_per_degree;
        let physical = self.pos + self.offset;
        let switch = (physical / turn).floor() * turn;
        self.homed = false;
        self.activity = Activity::Homing {
            target: switch - self.offset,
        };
        self.stalled = std::mem::take(&mut self.stall_armed);
    }

    /// Handles one command from the host; returns the frames to send back.
    fn handle(&mut self, msg: Message, out: &mut Vec<Message>) {
        self.stats.frames_received += 1;
        if self.hung {
            return;
        }
        if msg == Message::MotAckDcStatusUpdate {
            if self.ignore_acks > 0 {
                self.ignore_acks -= 1;
            } else {
                self.stats.acks_received += 1;
                self.unacked = 0;
            }
            return;
        }
        if self.no_reply > 0 {
            self.no_reply -= 1;
            return;
        }
        match msg {
            Message::HwReqInfo => {
                let (major, interim, minor) = self.cfg.firmware;
                out.push(Message::HwGetInfo(Box::new(HwInfoPayload {
                    serial: self.cfg.serial,
                    model: codec::to_text_field("TDC001"),
                    hw_type: 16,
                    firmware: [minor, interim, major, 0],
                    notes: codec::to_text_field("APT DC Motor Controller (gonio emulator)"),
                    hw_version: 1,
                    mod_state: 0,
                    channels: 1,
                })));
            }
            Message::HwStartUpdateMsgs => {
                self.updates_on = true;
                self.unacked = 0;
                self.next_status_at = Instant::now();
            }
            Message::HwStopUpdateMsgs => self.updates_on = false,
            Message::ModSetChanEnableState { enabled, .. } => {
                self.enabled = enabled;
                if !enabled {
                    self.activity = Activity::Idle;
                    self.vel = 0.0;
                }
            }
            Message::ModReqChanEnableState { chan } => {
                out.push(Message::ModGetChanEnableState {
                    chan,
                    enabled: self.enabled,
                });
            }
            Message::MotSetPosCounter { position, .. } => {
                let physical = self.pos + self.offset;
                self.pos = f64::from(position);
                self.offset = physical - self.pos;
            }
            Message::MotReqPosCounter { .. } => {
                out.push(Message::MotGetPosCounter {
                    chan: 1,
                    position: self.counts(),
                });
            }
            Message::MotSetVelParams(v) => {
                self.vel_params = v;
                self.vel_params_set = true;
            }
            Message::MotReqVelParams { .. } => out.push(Message::MotGetVelParams(self.vel_params)),
            Message::MotSetHomeParams(h) => self.home_params = h,
            Message::MotReqHomeParams { .. } => {
                out.push(Message::MotGetHomeParams(self.home_params))
            }
            Message::MotMoveHome { .. } => self.start_home(),
            Message::MotMoveAbsolute { position, .. } => self.start_move(f64::from(position)),
            Message::MotMoveRelative { distance, .. } => {
                let base = match self.activity {
                    Activity::Moving { target } => target,
                    _ => self.pos.round(),
                };
                self.start_move(base + f64::from(distance));
            }
            Message::MotMoveStop { mode, .. } => {
                self.stalled = false;
                if self.activity == Activity::Idle || mode == StopMode::Immediate || self.vel == 0.0
                {
                    self.vel = 0.0;
                    self.activity = Activity::Idle;
                    out.push(Message::MotMoveStopped(self.dc_status()));
                } else {
                    self.activity = Activity::Stopping;
                }
            }
            Message::MotReqDcStatusUpdate { .. } => {
                out.push(Message::MotGetDcStatusUpdate(self.dc_status()));
            }
            other => tracing::debug!(msg = other.name(), "emulator ignores"),
        }
    }

    /// Advances the simulation to `now` and emits completions and status updates.
    fn advance(&mut self, now: Instant, out: &mut Vec<Message>) {
        let dt_wall = now.saturating_duration_since(self.last_tick).as_secs_f64();
        self.last_tick = now;
        let mut remaining = dt_wall * self.cfg.time_scale;
        while remaining > 0.0 && self.activity != Activity::Idle {
            let dt = remaining.min(SUBSTEP_S);
            remaining -= dt;
            self.step(dt, out);
        }
        if self.updates_on
            && !self.hung
            && self.unacked < self.cfg.keepalive_limit
            && now >= self.next_status_at
        {
            out.push(Message::MotGetDcStatusUpdate(self.dc_status()));
            self.stats.status_updates_sent += 1;
            self.unacked += 1;
            self.next_status_at = now + self.cfg.status_interval;
            if self.unacked == self.cfg.keepalive_limit {
                tracing::debug!("emulator: no keep-alive ACK, status updates stop");
            }
        }
        self.stats.updates_suppressed = self.updates_on && self.unacked >= self.cfg.keepalive_limit;
    }

    /// One integration step of `dt` simulated seconds.
    fn step(&mut self, dt: f64, out: &mut Vec<Message>) {
        if self.stalled {
            return;
        }
        let a = self.acceleration();
        let target = match self.activity {
            Activity::Moving { target } | Activity::Homing { target } => target,
            Activity::Stopping => {
                // Decelerate to rest along the profile.
                let dv = a * dt;
                if self.vel.abs() <= dv {
                    self.vel = 0.0;
                    self.activity = Activity::Idle;
                    out.push(Message::MotMoveStopped(self.dc_status()));
                } else {
                    self.vel -= dv * self.vel.signum();
                    self.pos += self.vel * dt;
                    self.check_limits(out);
                }
                return;
            }
            Activity::Idle => return,
        };
        let v_max = self.cruise();
        let d = target - self.pos;
        if d.abs() < 1e-9 && self.vel.abs() <= a * dt {
            self.arrive(target, out);
            return;
        }
        let dir = d.signum();
        let toward = self.vel * dir;
        let v_new = if toward < 0.0 {
            // Moving away (a new target behind us): brake and turn round.
            self.vel + dir * a * dt
        } else if toward * toward / (2.0 * a) >= d.abs() {
            // In the braking zone: decelerate so as to stop exactly on the target (the
            // deceleration needed is v²/2d, a hair above `a` when the zone was entered late).
            let needed = toward * toward / (2.0 * d.abs());
            let slower = toward - needed * dt;
            if slower <= 0.0 {
                self.arrive(target, out);
                return;
            }
            dir * slower
        } else {
            dir * (toward + a * dt).min(v_max)
        };
        // Trapezoidal rule: exact for piecewise-constant acceleration.
        let next = self.pos + 0.5 * (self.vel + v_new) * dt;
        self.vel = v_new;
        if (target - next) * dir <= 0.0 {
            self.arrive(target, out);
        } else {
            self.pos = next;
            self.check_limits(out);
        }
    }

    fn arrive(&mut self, target: f64, out: &mut Vec<Message>) {
        self.pos = target;
        self.vel = 0.0;
        match std::mem::replace(&mut self.activity, Activity::Idle) {
            Activity::Homing { .. } => {
                // The counter reads 0 at the home switch.
                self.offset += self.pos;
                self.pos = 0.0;
                self.homed = true;
                out.push(Message::MotMoveHomed { chan: 1 });
            }
            Activity::Moving { .. } => out.push(Message::MotMoveCompleted(self.dc_status())),
            _ => {}
        }
        self.check_limits(out);
    }

    fn check_limits(&mut self, out: &mut Vec<Message>) {
        let Some((lo, hi)) = self.cfg.hard_limits_deg else {
            return;
        };
        let cpd = self.scaling.counts_per_degree;
        let physical = self.pos + self.offset;
        self.limit_flags = 0;
        let hit = if physical <= lo * cpd {
            self.limit_flags = status_bits::REVERSE_LIMIT;
            self.vel < 0.0
                || matches!(self.activity, Activity::Moving { target } if target + self.offset < lo * cpd)
        } else if physical >= hi * cpd {
            self.limit_flags = status_bits::FORWARD_LIMIT;
            self.vel > 0.0
                || matches!(self.activity, Activity::Moving { target } if target + self.offset > hi * cpd)
        } else {
            false
        };
        if hit && self.activity != Activity::Idle {
            self.pos = (physical.clamp(lo * cpd, hi * cpd) - self.offset).round();
            self.vel = 0.0;
            self.activity = Activity::Idle;
            out.push(Message::MotMoveStopped(self.dc_status()));
        }
    }

    fn inject(&mut self, fault: Fault) {
        let wire = |kind, only, count| WireFault {
            kind,
            only,
            remaining: count,
        };
        match fault {
            Fault::DropFrames { only, count } => {
                self.faults.push(wire(WireFaultKind::Drop, only, count))
            }
            Fault::DropBytes { only, count } => {
                self.faults
                    .push(wire(WireFaultKind::DropBytes, only, count))
            }
            Fault::Duplicate { only, count } => {
                self.faults
                    .push(wire(WireFaultKind::Duplicate, only, count))
            }
            Fault::Corrupt { only, count } => {
                self.faults.push(wire(WireFaultKind::Corrupt, only, count))
            }
            Fault::NoReply { count } => self.no_reply += count,
            Fault::IgnoreAcks { count } => self.ignore_acks += count,
            Fault::Stall => {
                if self.activity == Activity::Idle {
                    self.stall_armed = true;
                } else {
                    self.stalled = true;
                }
            }
            Fault::Hang => self.hung = true,
            Fault::Clear => {
                self.hung = false;
                self.faults.clear();
                self.no_reply = 0;
                self.ignore_acks = 0;
                self.stall_armed = false;
                self.stalled = false;
            }
        }
    }

    /// Wire bytes for outgoing messages, with armed wire faults applied.
    fn wire_bytes(&mut self, msgs: Vec<Message>) -> Vec<u8> {
        let mut bytes = Vec::new();
        if self.hung {
            return bytes;
        }
        for msg in msgs {
            let id = msg.id();
            let mut frame = encode(&Frame::to_host(self.cfg.source_address, msg));
            let fault = self
                .faults
                .iter_mut()
                .find(|f| f.remaining > 0 && f.only.is_none_or(|o| o == id))
                .map(|f| {
                    f.remaining -= 1;
                    f.kind
                });
            self.faults.retain(|f| f.remaining > 0);
            match fault {
                None => bytes.extend_from_slice(&frame),
                Some(WireFaultKind::Drop) => {}
                Some(WireFaultKind::DropBytes) => bytes.extend_from_slice(&frame[1..]),
                Some(WireFaultKind::Duplicate) => {
                    bytes.extend_from_slice(&frame);
                    bytes.extend_from_slice(&frame);
                }
                Some(WireFaultKind::Corrupt) => {
                    frame[1] ^= 0xFF;
                    bytes.extend_from_slice(&frame);
                }
            }
        }
        bytes
    }

    /// The USB cable was pulled: the host's session ends, the controller keeps its state.
    fn on_unplug(&mut self) {
        self.updates_on = false;
        self.unacked = 0;
    }
}

/// The PTY pair; the emulator keeps the slave open so that the master never sees a hang-up
/// between host sessions.
struct Pty {
    master: AsyncFd<File>,
    _slave: OwnedFd,
}

/// A PTY opened outside any runtime; becomes a [`Pty`] on the emulator thread.
struct RawPty {
    master: File,
    slave: OwnedFd,
}

impl RawPty {
    /// Registers the master with the current runtime (call on the emulator thread).
    fn register(self) -> io::Result<Pty> {
        // SAFETY: the `File` owns the master descriptor, which stays open and unchanged until
        // the `AsyncFd` (which owns the `File`) is dropped.
        let master = unsafe { AsyncFd::register_with_interest(self.master, Interest::READABLE) }?;
        Ok(Pty {
            master,
            _slave: self.slave,
        })
    }
}

fn open_pty(link: &Path) -> io::Result<RawPty> {
    use nix::sys::termios;
    let pair = nix::pty::openpty(None, None).map_err(io::Error::from)?;
    let mut t = termios::tcgetattr(&pair.slave).map_err(io::Error::from)?;
    termios::cfmakeraw(&mut t);
    termios::tcsetattr(&pair.slave, termios::SetArg::TCSANOW, &t).map_err(io::Error::from)?;
    let name = nix::unistd::ttyname(&pair.slave).map_err(io::Error::from)?;
    let flags =
        nix::fcntl::fcntl(&pair.master, nix::fcntl::FcntlArg::F_GETFL).map_err(io::Error::from)?;
    let flags = nix::fcntl::OFlag::from_bits_truncate(flags) | nix::fcntl::OFlag::O_NONBLOCK;
    nix::fcntl::fcntl(&pair.master, nix::fcntl::FcntlArg::F_SETFL(flags))
        .map_err(io::Error::from)?;
    // Publish atomically: a host retrying the path sees either nothing or the new PTY.
    let tmp = link.with_extension("new");
    let _ = std::fs::remove_file(&tmp);
    std::os::unix::fs::symlink(&name, &tmp)?;
    std::fs::rename(&tmp, link)?;
    Ok(RawPty {
        master: File::from(pair.master),
        slave: pair.slave,
    })
}

enum Control {
    Unplug(std::sync::mpsc::SyncSender<()>),
    Replug(std::sync::mpsc::SyncSender<io::Result<()>>),
    Shutdown,
}

/// Entry point of the emulator.
#[derive(Debug)]
pub struct Emulator;

/// Handle to a running emulator; dropping it stops the emulator and removes its PTY link.
pub struct EmulatorHandle {
    path: PathBuf,
    temp_dir: Option<PathBuf>,
    sim: Arc<Mutex<Sim>>,
    ctl: mpsc::UnboundedSender<Control>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl std::fmt::Debug for EmulatorHandle {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EmulatorHandle")
            .field("path", &self.path)
            .finish_non_exhaustive()
    }
}

static INSTANCE: AtomicU64 = AtomicU64::new(0);

impl Emulator {
    /// Opens the PTY and starts the emulator thread.
    pub fn spawn(cfg: EmulatorConfig) -> io::Result<EmulatorHandle> {
        let positive = |x: f64| x.is_finite() && x > 0.0;
        if !(positive(cfg.counts_per_degree) && positive(cfg.time_scale)) {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                "emulator: counts_per_degree and time_scale must be finite and > 0",
            ));
        }
        let (path, temp_dir) = match &cfg.link_path {
            Some(p) => (p.clone(), None),
            None => {
                let n = INSTANCE.fetch_add(1, Ordering::Relaxed);
                let dir =
                    std::env::temp_dir().join(format!("gonio-tdc001-{}-{n}", std::process::id()));
                std::fs::create_dir_all(&dir)?;
                (dir.join("ttyTDC001"), Some(dir))
            }
        };
        // Opened here so that errors reach the caller; registered with the emulator's own
        // runtime on its thread (a caller's runtime, if any, is never touched).
        let pty = open_pty(&path)?;
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()?;
        let sim = Arc::new(Mutex::new(Sim::new(cfg)));
        let (ctl, ctl_rx) = mpsc::unbounded_channel();
        let thread_sim = Arc::clone(&sim);
        let thread_path = path.clone();
        let thread = std::thread::Builder::new()
            .name("tdc001-emulator".into())
            .spawn(move || runtime.block_on(run(pty, thread_path, thread_sim, ctl_rx)))?;
        Ok(EmulatorHandle {
            path,
            temp_dir,
            sim,
            ctl,
            thread: Some(thread),
        })
    }
}

fn lock(sim: &Mutex<Sim>) -> MutexGuard<'_, Sim> {
    // A panic inside the simulation would be a bug; keep serving the state regardless.
    sim.lock().unwrap_or_else(|p| p.into_inner())
}

async fn read_some(pty: &Option<Pty>, buf: &mut [u8]) -> io::Result<usize> {
    let Some(pty) = pty else {
        return std::future::pending().await;
    };
    loop {
        let mut guard = pty.master.readable().await?;
        match guard.try_io(|f| f.get_ref().read(buf)) {
            Ok(result) => return result,
            Err(_would_block) => continue,
        }
    }
}

/// Writes what the PTY takes; a full buffer (nobody reading) drops the rest, like a real
/// controller whose USB host stopped polling.
fn write_out(pty: &Option<Pty>, bytes: &[u8], sim: &mut Sim) {
    let Some(pty) = pty else { return };
    let mut rest = bytes;
    while !rest.is_empty() {
        match pty.master.get_ref().write(rest) {
            Ok(0) => break,
            Ok(n) => rest = &rest[n..],
            Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
            Err(_) => {
                sim.stats.overflowed_frames += 1;
                break;
            }
        }
    }
}

async fn run(
    pty: RawPty,
    path: PathBuf,
    sim: Arc<Mutex<Sim>>,
    mut ctl: mpsc::UnboundedReceiver<Control>,
) {
    let mut pty = match pty.register() {
        Ok(p) => Some(p),
        Err(e) => {
            tracing::error!(error = %e, "emulator: cannot poll the PTY");
            None
        }
    };
    let mut frames = FrameBuffer::new(Side::Controller);
    let mut tick = tokio::time::interval(TICK);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut buf = [0u8; 512];
    loop {
        tokio::select! {
            c = ctl.recv() => match c {
                None | Some(Control::Shutdown) => break,
                Some(Control::Unplug(done)) => {
                    pty = None;
                    let _ = std::fs::remove_file(&path);
                    frames.clear();
                    lock(&sim).on_unplug();
                    let _ = done.send(());
                }
                Some(Control::Replug(done)) => {
                    let result = if pty.is_some() {
                        Ok(())
                    } else {
                        open_pty(&path).and_then(RawPty::register).map(|p| pty = Some(p))
                    };
                    let _ = done.send(result);
                }
            },
            n = read_some(&pty, &mut buf) => match n {
                Ok(0) => {}
                Ok(n) => {
                    frames.extend(&buf[..n]);
                    let mut s = lock(&sim);
                    let mut out = Vec::new();
                    while let Some(frame) = frames.next_frame() {
                        s.handle(frame.msg, &mut out);
                    }
                    s.stats.garbage_bytes_received = frames.skipped();
                    let bytes = s.wire_bytes(out);
                    write_out(&pty, &bytes, &mut s);
                }
                Err(e) => {
                    tracing::debug!(error = %e, "emulator: PTY read failed");
                    tokio::time::sleep(TICK).await;
                }
            },
            _ = tick.tick() => {
                let mut s = lock(&sim);
                let mut out = Vec::new();
                s.advance(Instant::now(), &mut out);
                if !out.is_empty() {
                    let bytes = s.wire_bytes(out);
                    write_out(&pty, &bytes, &mut s);
                }
            }
        }
    }
}

impl EmulatorHandle {
    /// Path of the emulated serial port (a symlink to the current PTY).
    pub fn pty_path(&self) -> &Path {
        &self.path
    }

    /// The simulated stage angle on the position counter, degrees.
    pub fn position_deg(&self) -> f64 {
        let s = lock(&self.sim);
        s.pos / s.scaling.counts_per_degree
    }

    /// The position counter, counts.
    pub fn position_counts(&self) -> i32 {
        lock(&self.sim).counts()
    }

    /// The physical angle above the home switch, degrees (independent of the counter).
    pub fn physical_deg(&self) -> f64 {
        let s = lock(&self.sim);
        (s.pos + s.offset) / s.scaling.counts_per_degree
    }

    /// Whether the stage is in motion (moving, homing or stopping).
    pub fn is_moving(&self) -> bool {
        lock(&self.sim).activity != Activity::Idle
    }

    pub fn is_homed(&self) -> bool {
        lock(&self.sim).homed
    }

    pub fn stats(&self) -> EmulatorStats {
        lock(&self.sim).stats
    }

    pub fn inject(&self, fault: Fault) {
        lock(&self.sim).inject(fault);
    }

    /// Pulls the "USB cable": closes the PTY and removes the link. Returns once done.
    pub fn unplug(&self) {
        let (tx, rx) = std::sync::mpsc::sync_channel(1);
        if self.ctl.send(Control::Unplug(tx)).is_ok() {
            let _ = rx.recv_timeout(Duration::from_secs(5));
        }
    }

    /// Plugs the cable back: a new PTY behind the same link path.
    pub fn replug(&self) -> io::Result<()> {
        let (tx, rx) = std::sync::mpsc::sync_channel(1);
        self.ctl
            .send(Control::Replug(tx))
            .map_err(|_| io::Error::other("emulator thread has ended"))?;
        rx.recv_timeout(Duration::from_secs(5))
            .map_err(|_| io::Error::other("emulator thread did not answer"))?
    }
}

impl Drop for EmulatorHandle {
    fn drop(&mut self) {
        let _ = self.ctl.send(Control::Shutdown);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        let _ = std::fs::remove_file(&self.path);
        if let Some(dir) = &self.temp_dir {
            let _ = std::fs::remove_dir_all(dir);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sim() -> Sim {
        Sim::new(EmulatorConfig::default())
    }

    fn run_until_idle(s: &mut Sim, out: &mut Vec<Message>) -> f64 {
        let mut t = 0.0;
        while s.activity != Activity::Idle && t < 1000.0 {
            s.step(0.001, out);
            t += 0.001;
        }
        t
    }

    fn set_up(s: &mut Sim) {
        let mut out = Vec::new();
        s.handle(
            Message::ModSetChanEnableState {
                chan: 1,
                enabled: true,
            },
            &mut out,
        );
        let sc = s.scaling;
        s.handle(
            Message::MotSetVelParams(VelParams {
                chan: 1,
                min_velocity: 0,
                acceleration: sc.acceleration_to_apt(5.0),
                max_velocity: sc.velocity_to_apt(5.0),
            }),
            &mut out,
        );
    }

    #[test]
    fn trapezoidal_move_takes_the_analytic_time_and_lands_exactly() {
        let mut s = sim();
        set_up(&mut s);
        let mut out = Vec::new();
        s.handle(
            Message::MotMoveAbsolute {
                chan: 1,
                position: 16384,
            },
            &mut out,
        );
        let t = run_until_idle(&mut s, &mut out);
        // 10° at v = 5°/s, a = 5°/s² (rounded to APT units): d/v + v/a = 3 s.
        assert!((t - 3.0).abs() < 0.01, "move took {t} s");
        assert_eq!(s.counts(), 16384);
        assert!(matches!(out.last(), Some(Message::MotMoveCompleted(st)) if st.position == 16384));
    }

    proptest::proptest! {
        // Shrunk failures are kept under tests/data (the crate's top level is fixed).
        #![proptest_config(proptest::prelude::ProptestConfig {
            failure_persistence: Some(Box::new(
                proptest::test_runner::FileFailurePersistence::Direct(
                    "tests/data/proptest/motor-emulator.txt",
                ),
            )),
            ..proptest::prelude::ProptestConfig::with_cases(48)
        })]

        /// Any move lands on its exact count after the analytic trapezoid time of the velocity
        /// and acceleration the controller actually holds (after rounding to APT units).
        #[test]
        fn moves_follow_the_trapezoid_and_land_exactly(
            start in -200_000i32..200_000,
            distance in -300_000i32..300_000,
            v_deg_s in 0.5f64..20.0,
            a_deg_s2 in 0.5f64..40.0,
        ) {
            let mut s = sim();
            let mut out = Vec::new();
            s.handle(Message::ModSetChanEnableState { chan: 1, enabled: true }, &mut out);
            let sc = s.scaling;
            let vel = VelParams {
                chan: 1,
                min_velocity: 0,
                acceleration: sc.acceleration_to_apt(a_deg_s2),
                max_velocity: sc.velocity_to_apt(v_deg_s),
            };
            s.handle(Message::MotSetVelParams(vel), &mut out);
            s.handle(Message::MotSetPosCounter { chan: 1, position: start }, &mut out);
            let target = start.saturating_add(distance);
            s.handle(Message::MotMoveAbsolute { chan: 1, position: target }, &mut out);
            let t = run_until_idle(&mut s, &mut out);
            let v = sc.apt_to_velocity(vel.max_velocity);
            let a = sc.apt_to_acceleration(vel.acceleration);
            let expected = super::super::config::trapezoid_time_s(
                f64::from(distance) / sc.counts_per_degree,
                v,
                a,
            );
            proptest::prop_assert_eq!(s.counts(), target);
            proptest::prop_assert!(
                (t - expected).abs() <= 0.01 + 0.002 * expected,
                "took {} s, trapezoid says {} s", t, expected
            );
        }
    }

    #[test]
    fn stale_velocity_parameters_move_the_wrong_way() {
        let mut s = sim();
        let mut out = Vec::new();
        s.handle(
            Message::ModSetChanEnableState {
                chan: 1,
                enabled: true,
            },
            &mut out,
        );
        s.handle(
            Message::MotMoveAbsolute {
                chan: 1,
                position: 1000,
            },
            &mut out,
        );
        run_until_idle(&mut s, &mut out);
        assert_eq!(s.counts(), -1000);
    }

    #[test]
    fn homing_needs_a_home_velocity_and_zeroes_the_counter_at_the_switch() {
        let mut s = sim();
        set_up(&mut s);
        let mut out = Vec::new();
        s.handle(Message::MotMoveHome { chan: 1 }, &mut out);
        let t = run_until_idle(&mut s, &mut out);
        assert!(t >= 999.0 && !s.homed, "homed with a zero home velocity");
        let sc = s.scaling;
        s.handle(
            Message::MotSetHomeParams(HomeParams {
                chan: 1,
                direction: 2,
                limit_switch: 1,
                velocity: sc.velocity_to_apt(5.0),
                offset: 0,
            }),
            &mut out,
        );
        s.handle(Message::MotMoveHome { chan: 1 }, &mut out);
        run_until_idle(&mut s, &mut out);
        assert!(s.homed);
        assert_eq!(s.counts(), 0);
        // Started at 37° above the switch.
        assert!(((s.pos + s.offset) / sc.counts_per_degree).abs() < 1e-9);
        assert_eq!(out.last(), Some(&Message::MotMoveHomed { chan: 1 }));
    }

    #[test]
    fn limit_switch_stops_a_move() {
        let mut s = Sim::new(EmulatorConfig {
            hard_limits_deg: Some((-10.0, 50.0)),
            ..Default::default()
        });
        set_up(&mut s);
        let mut out = Vec::new();
        // Physical 37° at counter 0: the forward switch is 13° ahead.
        s.handle(
            Message::MotMoveAbsolute {
                chan: 1,
                position: 20 * 1638,
            },
            &mut out,
        );
        run_until_idle(&mut s, &mut out);
        let Some(Message::MotMoveStopped(st)) = out.last() else {
            panic!("no MOVE_STOPPED: {out:?}")
        };
        assert!(st.status & status_bits::FORWARD_LIMIT != 0);
        assert!((f64::from(st.position) / 1638.4 - 13.0).abs() < 0.01);
    }

    #[test]
    fn keepalive_rule_stops_updates_after_the_limit() {
        let mut s = Sim::new(EmulatorConfig {
            status_interval: Duration::from_millis(1),
            keepalive_limit: 5,
            ..Default::default()
        });
        let mut out = Vec::new();
        s.handle(Message::HwStartUpdateMsgs, &mut out);
        let t0 = Instant::now();
        for i in 0..20u64 {
            s.advance(t0 + Duration::from_millis(2 * i), &mut out);
        }
        assert_eq!(out.len(), 5);
        assert!(s.stats.updates_suppressed);
        s.handle(Message::MotAckDcStatusUpdate, &mut out);
        s.advance(t0 + Duration::from_millis(100), &mut out);
        assert_eq!(out.len(), 6);
    }

    #[test]
    fn wire_faults_apply_to_matching_frames_only() {
        let mut s = sim();
        s.inject(Fault::DropFrames {
            only: Some(codec::id::MOT_MOVE_COMPLETED),
            count: 1,
        });
        let st = s.dc_status();
        let bytes = s.wire_bytes(vec![
            Message::MotGetDcStatusUpdate(st),
            Message::MotMoveCompleted(st),
            Message::MotMoveCompleted(st),
        ]);
        assert_eq!(bytes.len(), 40);
        assert!(s.faults.is_empty());
        s.inject(Fault::Duplicate {
            only: None,
            count: 1,
        });
        assert_eq!(s.wire_bytes(vec![Message::HwResponse]).len(), 12);
    }
}
