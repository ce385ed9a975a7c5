//! The connect sequence: [`MotorHandle::connect`] opens the port, runs [`initialise`] and starts
//! the actor task; [`initialise`] is also what the actor repeats after a reconnect.

use super::{Actor, CHAN, HwInfo, LinkState, MotorHandle, MotorStatus};
use crate::instrument::motor::codec::{self, DcStatus, HomeParams, Message, VelParams};
use crate::instrument::motor::config::{MotorConfig, secs};
use crate::instrument::motor::error::MotorError;
use crate::instrument::motor::transport::Transport;
use std::collections::VecDeque;
use std::time::Duration;
use tokio::sync::{mpsc, watch};
use tokio::time::Instant;

/// Homing direction and limit switch written at connect: reverse, onto the reverse switch.
const HOME_DIRECTION_REVERSE: u16 = 2;
const HOME_LIMIT_REVERSE: u16 = 1;

impl MotorHandle {
    /// Opens `port_path`, runs the connect sequence and starts the actor task. Fails with a
    /// typed error (and no task left behind) if the controller cannot be set up.
    pub async fn connect(port_path: &str, cfg: MotorConfig) -> Result<MotorHandle, MotorError> {
        cfg.validate()?;
        let mut transport = Transport::open(port_path, secs(cfg.timeouts.write_s)).await?;
        let (info, dc) = initialise(&mut transport, &cfg).await?;
        let scaling = cfg.scaling();
        tracing::info!(
            port = port_path,
            serial = info.serial,
            model = %info.model,
            firmware = %info.firmware,
            "motor controller connected"
        );
        let (tx, rx) = mpsc::channel(32);
        let (status_tx, status) = watch::channel(Some(MotorStatus::from_dc(&dc, &scaling)));
        let (link_tx, link) = watch::channel(LinkState::Connected);
        let now = Instant::now();
        let actor = Actor {
            port: port_path.to_string(),
            scaling,
            cfg,
            rx,
            status_tx,
            link_tx,
            link: Some(transport),
            reconnect_at: now,
            backoff: Duration::ZERO,
            last_dc: dc,
            last_frame_at: now,
            last_status_at: now,
            last_restart_at: now,
            last_keepalive: now,
            requests: VecDeque::new(),
            motion: None,
            stops: Vec::new(),
            deferred: None,
        };
        tokio::spawn(actor.run());
        Ok(MotorHandle {
            tx,
            status,
            link,
            info,
        })
    }
}

/// Sends `msg` and waits for the first frame `pick` accepts, retrying on timeout. Frames it
/// does not want (periodic status, unsolicited completions) are skipped; a HW_RICHRESPONSE
/// about `msg` fails the exchange. Used by the connect sequence, before the actor loop runs.
async fn exchange<T>(
    t: &mut Transport,
    cfg: &MotorConfig,
    msg: Message,
    expected: &'static str,
    mut pick: impl FnMut(&Message) -> Option<T>,
) -> Result<T, MotorError> {
    let attempts = cfg.timeouts.attempts;
    for attempt in 1..=attempts {
        t.send(&msg).await?;
        let deadline = Instant::now() + secs(cfg.timeouts.reply_s);
        loop {
            match tokio::time::timeout_at(deadline, t.recv()).await {
                Ok(Ok(frame)) => {
                    if let Some(v) = pick(&frame.msg) {
                        return Ok(v);
                    }
                    if let Message::HwRichResponse(r) = &frame.msg
                        && r.msg_ident == msg.id()
                    {
                        return Err(controller_error("connect", r));
                    }
                }
                Ok(Err(e)) => return Err(e.into()),
                Err(_) => {
                    tracing::debug!(request = msg.name(), attempt, "no reply yet");
                    break;
                }
            }
        }
    }
    Err(MotorError::NoReply {
        port: t.port().to_string(),
        command: msg.name(),
        expected,
        attempts,
    })
}

pub(super) fn controller_error(command: &'static str, r: &codec::RichResponse) -> MotorError {
    MotorError::Controller {
        command,
        offending: codec::name_of(r.msg_ident),
        code: r.code,
        notes: codec::text_field(&r.notes),
    }
}

/// The connect sequence (see the module doc). Returns the identity and a first status.
pub async fn initialise(
    t: &mut Transport,
    cfg: &MotorConfig,
) -> Result<(HwInfo, DcStatus), MotorError> {
    let scaling = cfg.scaling();
    let info = exchange(t, cfg, Message::HwReqInfo, "HW_GET_INFO", |m| match m {
        Message::HwGetInfo(p) => Some(HwInfo::from(&**p)),
        _ => None,
    })
    .await?;
    t.send(&Message::HwNoFlashProgramming).await?;
    t.send(&Message::ModSetChanEnableState {
        chan: CHAN,
        enabled: true,
    })
    .await?;
    let enabled = exchange(
        t,
        cfg,
        Message::ModReqChanEnableState { chan: CHAN },
        "MOD_GET_CHANENABLESTATE",
        |m| match m {
            Message::ModGetChanEnableState { enabled, .. } => Some(*enabled),
            _ => None,
        },
    )
    .await?;
    if !enabled {
        return Err(MotorError::ConfigMismatch {
            what: "channel 1 enable state",
            sent: "enabled".into(),
            got: "disabled".into(),
        });
    }
    let vel = VelParams {
        chan: u16::from(CHAN),
        min_velocity: 0,
        acceleration: scaling.acceleration_to_apt(cfg.acceleration_deg_s2),
        max_velocity: scaling.velocity_to_apt(cfg.velocity_deg_s),
    };
    t.send(&Message::MotSetVelParams(vel)).await?;
    let got = exchange(
        t,
        cfg,
        Message::MotReqVelParams { chan: CHAN },
        "MOT_GET_VELPARAMS",
        |m| match m {
            Message::MotGetVelParams(v) => Some(*v),
            _ => None,
        },
    )
    .await?;
    if got != vel {
        return Err(MotorError::ConfigMismatch {
            what: "velocity parameters",
            sent: format!("{vel:?}"),
            got: format!("{got:?}"),
        });
    }
    let home = HomeParams {
        chan: u16::from(CHAN),
        direction: HOME_DIRECTION_REVERSE,
        limit_switch: HOME_LIMIT_REVERSE,
        velocity: scaling.velocity_to_apt(cfg.home_velocity_deg_s),
        offset: 0,
    };
    t.send(&Message::MotSetHomeParams(home)).await?;
    let got = exchange(
        t,
        cfg,
        Message::MotReqHomeParams { chan: CHAN },
        "MOT_GET_HOMEPARAMS",
        |m| match m {
            Message::MotGetHomeParams(h) => Some(*h),
            _ => None,
        },
    )
    .await?;
    if got != home {
        return Err(MotorError::ConfigMismatch {
            what: "homing parameters",
            sent: format!("{home:?}"),
            got: format!("{got:?}"),
        });
    }
    t.send(&Message::HwStartUpdateMsgs).await?;
    let dc = exchange(
        t,
        cfg,
        Message::MotReqDcStatusUpdate { chan: CHAN },
        "MOT_GET_DCSTATUSUPDATE",
        |m| match m {
            Message::MotGetDcStatusUpdate(s) => Some(*s),
            _ => None,
        },
    )
    .await?;
    Ok((info, dc))
}
