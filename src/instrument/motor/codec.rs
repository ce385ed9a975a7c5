//! Pure, synchronous APT codec: typed [`Message`]s ⇄ bytes, no I/O.
//!
//! An APT frame starts with a 6-byte header. Short frames carry two parameter bytes in the
//! header: `id u16 LE, p1, p2, dest, src`. Long frames carry a payload after it:
//! `id u16 LE, len u16 LE, dest | 0x80, src` followed by `len` bytes. All multi-byte fields are
//! little endian. The protocol has no checksum and no start-of-frame marker, so a reader that
//! lost sync can only find the next frame by plausibility: a known message id, the short/long
//! flag and payload length that message must have, and addresses that make sense for the side
//! that is listening. [`decode`] applies exactly those checks and answers one of
//! [`Decoded::Message`], [`Decoded::Incomplete`] (wait for more bytes, a normal state) or
//! [`Decoded::Garbage`] (skip that many bytes and try again).
//!
//! Flow: the transport appends received bytes to a buffer, calls [`decode`] until it answers
//! `Incomplete`, and drains what was consumed or skipped; outgoing messages go through
//! [`encode`]. The same codec serves the emulator, which listens as the controller
//! ([`Side::Controller`]) where the driver listens as the host ([`Side::Host`]).

/// Address of the host PC in APT headers.
pub const HOST: u8 = 0x01;
/// Address of a single-channel USB controller such as the TDC001 ("generic USB unit").
pub const CONTROLLER: u8 = 0x50;
/// Some controllers answer with source 0x00 instead of 0x50; the host accepts both.
pub const CONTROLLER_ALT: u8 = 0x00;

const LONG_FLAG: u8 = 0x80;
/// Size of every APT header.
pub const HEADER_LEN: usize = 6;

/// Message ids (the `MGMSG_*` names of the protocol document without the prefix).
pub mod id {
    pub const HW_DISCONNECT: u16 = 0x0002;
    pub const HW_REQ_INFO: u16 = 0x0005;
    pub const HW_GET_INFO: u16 = 0x0006;
    pub const HW_START_UPDATEMSGS: u16 = 0x0011;
    pub const HW_STOP_UPDATEMSGS: u16 = 0x0012;
    pub const HW_NO_FLASH_PROGRAMMING: u16 = 0x0018;
    pub const HW_RESPONSE: u16 = 0x0080;
    pub const HW_RICHRESPONSE: u16 = 0x0081;
    pub const MOD_SET_CHANENABLESTATE: u16 = 0x0210;
    pub const MOD_REQ_CHANENABLESTATE: u16 = 0x0211;
    pub const MOD_GET_CHANENABLESTATE: u16 = 0x0212;
    pub const MOT_SET_POSCOUNTER: u16 = 0x0410;
    pub const MOT_REQ_POSCOUNTER: u16 = 0x0411;
    pub const MOT_GET_POSCOUNTER: u16 = 0x0412;
    pub const MOT_SET_VELPARAMS: u16 = 0x0413;
    pub const MOT_REQ_VELPARAMS: u16 = 0x0414;
    pub const MOT_GET_VELPARAMS: u16 = 0x0415;
    pub const MOT_SET_HOMEPARAMS: u16 = 0x0440;
    pub const MOT_REQ_HOMEPARAMS: u16 = 0x0441;
    pub const MOT_GET_HOMEPARAMS: u16 = 0x0442;
    pub const MOT_MOVE_HOME: u16 = 0x0443;
    pub const MOT_MOVE_HOMED: u16 = 0x0444;
    pub const MOT_MOVE_RELATIVE: u16 = 0x0448;
    pub const MOT_MOVE_ABSOLUTE: u16 = 0x0453;
    pub const MOT_MOVE_COMPLETED: u16 = 0x0464;
    pub const MOT_MOVE_STOP: u16 = 0x0465;
    pub const MOT_MOVE_STOPPED: u16 = 0x0466;
    pub const MOT_REQ_DCSTATUSUPDATE: u16 = 0x0490;
    pub const MOT_GET_DCSTATUSUPDATE: u16 = 0x0491;
    pub const MOT_ACK_DCSTATUSUPDATE: u16 = 0x0492;
}

/// Status bits of the DC servo status word (`MOT_GET_DCSTATUSUPDATE` and friends).
pub mod status_bits {
    pub const FORWARD_LIMIT: u32 = 0x0000_0001;
    pub const REVERSE_LIMIT: u32 = 0x0000_0002;
    pub const MOVING_FORWARD: u32 = 0x0000_0010;
    pub const MOVING_REVERSE: u32 = 0x0000_0020;
    pub const JOGGING_FORWARD: u32 = 0x0000_0040;
    pub const JOGGING_REVERSE: u32 = 0x0000_0080;
    pub const HOMING: u32 = 0x0000_0200;
    pub const HOMED: u32 = 0x0000_0400;
    pub const SETTLED: u32 = 0x0000_2000;
    pub const MOTION_ERROR: u32 = 0x0000_4000;
    pub const CURRENT_LIMIT: u32 = 0x0100_0000;
    pub const ENABLED: u32 = 0x8000_0000;
    /// Any bit that means the stage is in motion.
    pub const IN_MOTION: u32 =
        MOVING_FORWARD | MOVING_REVERSE | JOGGING_FORWARD | JOGGING_REVERSE | HOMING;
}

/// The 14-byte DC servo status carried by MOVE_COMPLETED, MOVE_STOPPED and
/// GET_DCSTATUSUPDATE: `chan u16, position i32, velocity u16, reserved u16, status u32`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DcStatus {
    pub chan: u16,
    /// Position counter, encoder counts.
    pub position: i32,
    /// Velocity as reported by the controller (coarse; the driver does not rely on it).
    pub velocity: u16,
    /// The reserved word (motor current on some firmware); kept so frames round-trip.
    pub reserved: u16,
    /// Status bits, see [`status_bits`].
    pub status: u32,
}

/// Velocity profile parameters in APT units: velocity = counts/s × T × 65536 and
/// acceleration = counts/s² × T² × 65536 with T = 2048 / 6e6 s (see `config::Scaling`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct VelParams {
    pub chan: u16,
    pub min_velocity: i32,
    pub acceleration: i32,
    pub max_velocity: i32,
}

/// Homing parameters: direction (1 forward, 2 reverse), limit switch (1 hardware reverse,
/// 4 hardware forward), home velocity in APT velocity units, offset distance in counts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HomeParams {
    pub chan: u16,
    pub direction: u16,
    pub limit_switch: u16,
    pub velocity: i32,
    pub offset: i32,
}

/// Payload of HW_GET_INFO (84 bytes): serial u32, model char[8], type u16, firmware 4 bytes
/// (minor, interim, major, unused), notes char[48], 12 spare bytes, hardware version u16,
/// modification state u16, number of channels u16.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HwInfoPayload {
    pub serial: u32,
    pub model: [u8; 8],
    pub hw_type: u16,
    pub firmware: [u8; 4],
    pub notes: [u8; 48],
    pub hw_version: u16,
    pub mod_state: u16,
    pub channels: u16,
}

/// HW_RICHRESPONSE: the controller's error report; `msg_ident` names the offending message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RichResponse {
    pub msg_ident: u16,
    pub code: u16,
    pub notes: [u8; 64],
}

/// MOVE_STOP modes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopMode {
    /// Stop at once (byte 0x01).
    Immediate,
    /// Decelerate along the velocity profile (byte 0x02).
    Profiled,
}

/// Every APT message this crate speaks, in both directions. Short-frame channel fields are a
/// single byte (`p1`), long-frame ones a u16.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Message {
    HwDisconnect,
    HwReqInfo,
    HwGetInfo(Box<HwInfoPayload>),
    HwStartUpdateMsgs,
    HwStopUpdateMsgs,
    HwNoFlashProgramming,
    HwResponse,
    HwRichResponse(Box<RichResponse>),
    ModSetChanEnableState { chan: u8, enabled: bool },
    ModReqChanEnableState { chan: u8 },
    ModGetChanEnableState { chan: u8, enabled: bool },
    MotSetPosCounter { chan: u16, position: i32 },
    MotReqPosCounter { chan: u8 },
    MotGetPosCounter { chan: u16, position: i32 },
    MotSetVelParams(VelParams),
    MotReqVelParams { chan: u8 },
    MotGetVelParams(VelParams),
    MotSetHomeParams(HomeParams),
    MotReqHomeParams { chan: u8 },
    MotGetHomeParams(HomeParams),
    MotMoveHome { chan: u8 },
    MotMoveHomed { chan: u8 },
    MotMoveRelative { chan: u16, distance: i32 },
    MotMoveAbsolute { chan: u16, position: i32 },
    MotMoveCompleted(DcStatus),
    MotMoveStop { chan: u8, mode: StopMode },
    MotMoveStopped(DcStatus),
    MotReqDcStatusUpdate { chan: u8 },
    MotGetDcStatusUpdate(DcStatus),
    MotAckDcStatusUpdate,
}

/// One frame: a message with the header's destination and source addresses.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frame {
    pub dest: u8,
    pub src: u8,
    pub msg: Message,
}

impl Frame {
    /// A frame from the host to the controller.
    pub fn to_controller(msg: Message) -> Frame {
        Frame {
            dest: CONTROLLER,
            src: HOST,
            msg,
        }
    }

    /// A frame from the controller (answering with `src`) to the host.
    pub fn to_host(src: u8, msg: Message) -> Frame {
        Frame {
            dest: HOST,
            src,
            msg,
        }
    }
}

/// Which end of the link is decoding; it decides which addresses are plausible.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// The driver: accepts frames to 0x01 from 0x50 or 0x00.
    Host,
    /// The emulator: accepts frames to 0x50 from 0x01.
    Controller,
}

impl Side {
    fn accepts(self, dest: u8, src: u8) -> bool {
        match self {
            Side::Host => dest == HOST && (src == CONTROLLER || src == CONTROLLER_ALT),
            Side::Controller => dest == CONTROLLER && src == HOST,
        }
    }
}

/// Result of one [`decode`] step.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Decoded {
    /// A whole frame, and how many bytes of the buffer it used.
    Message(Frame, usize),
    /// The buffer holds the start of a plausible frame: read more bytes.
    Incomplete,
    /// The buffer does not start with a plausible frame: drop this many bytes (≥ 1).
    Garbage(usize),
}

/// Frame shape a message id must have.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Shape {
    Short,
    Long(usize),
}

fn shape_of(id: u16) -> Option<Shape> {
    use id::*;
    Some(match id {
        HW_DISCONNECT
        | HW_REQ_INFO
        | HW_START_UPDATEMSGS
        | HW_STOP_UPDATEMSGS
        | HW_NO_FLASH_PROGRAMMING
        | HW_RESPONSE
        | MOD_SET_CHANENABLESTATE
        | MOD_REQ_CHANENABLESTATE
        | MOD_GET_CHANENABLESTATE
        | MOT_REQ_POSCOUNTER
        | MOT_REQ_VELPARAMS
        | MOT_REQ_HOMEPARAMS
        | MOT_MOVE_HOME
        | MOT_MOVE_HOMED
        | MOT_MOVE_STOP
        | MOT_REQ_DCSTATUSUPDATE
        | MOT_ACK_DCSTATUSUPDATE => Shape::Short,
        HW_GET_INFO => Shape::Long(84),
        HW_RICHRESPONSE => Shape::Long(68),
        MOT_SET_POSCOUNTER | MOT_GET_POSCOUNTER | MOT_MOVE_RELATIVE | MOT_MOVE_ABSOLUTE => {
            Shape::Long(6)
        }
        MOT_SET_VELPARAMS | MOT_GET_VELPARAMS | MOT_SET_HOMEPARAMS | MOT_GET_HOMEPARAMS => {
            Shape::Long(14)
        }
        MOT_MOVE_COMPLETED | MOT_MOVE_STOPPED | MOT_GET_DCSTATUSUPDATE => Shape::Long(14),
        _ => return None,
    })
}

impl Message {
    /// The message id on the wire.
    pub fn id(&self) -> u16 {
        use Message::*;
        match self {
            HwDisconnect => id::HW_DISCONNECT,
            HwReqInfo => id::HW_REQ_INFO,
            HwGetInfo(_) => id::HW_GET_INFO,
            HwStartUpdateMsgs => id::HW_START_UPDATEMSGS,
            HwStopUpdateMsgs => id::HW_STOP_UPDATEMSGS,
            HwNoFlashProgramming => id::HW_NO_FLASH_PROGRAMMING,
            HwResponse => id::HW_RESPONSE,
            HwRichResponse(_) => id::HW_RICHRESPONSE,
            ModSetChanEnableState { .. } => id::MOD_SET_CHANENABLESTATE,
            ModReqChanEnableState { .. } => id::MOD_REQ_CHANENABLESTATE,
            ModGetChanEnableState { .. } => id::MOD_GET_CHANENABLESTATE,
            MotSetPosCounter { .. } => id::MOT_SET_POSCOUNTER,
            MotReqPosCounter { .. } => id::MOT_REQ_POSCOUNTER,
            MotGetPosCounter { .. } => id::MOT_GET_POSCOUNTER,
            MotSetVelParams(_) => id::MOT_SET_VELPARAMS,
            MotReqVelParams { .. } => id::MOT_REQ_VELPARAMS,
            MotGetVelParams(_) => id::MOT_GET_VELPARAMS,
            MotSetHomeParams(_) => id::MOT_SET_HOMEPARAMS,
            MotReqHomeParams { .. } => id::MOT_REQ_HOMEPARAMS,
            MotGetHomeParams(_) => id::MOT_GET_HOMEPARAMS,
            MotMoveHome { .. } => id::MOT_MOVE_HOME,
            MotMoveHomed { .. } => id::MOT_MOVE_HOMED,
            MotMoveRelative { .. } => id::MOT_MOVE_RELATIVE,
            MotMoveAbsolute { .. } => id::MOT_MOVE_ABSOLUTE,
            MotMoveCompleted(_) => id::MOT_MOVE_COMPLETED,
            MotMoveStop { .. } => id::MOT_MOVE_STOP,
            MotMoveStopped(_) => id::MOT_MOVE_STOPPED,
            MotReqDcStatusUpdate { .. } => id::MOT_REQ_DCSTATUSUPDATE,
            MotGetDcStatusUpdate(_) => id::MOT_GET_DCSTATUSUPDATE,
            MotAckDcStatusUpdate => id::MOT_ACK_DCSTATUSUPDATE,
        }
    }

    /// The protocol document's name, for logs and error messages.
    pub fn name(&self) -> &'static str {
        name_of(self.id())
    }
}

/// The protocol document's name of a message id (`"?"` for ids this codec does not know).
pub fn name_of(msg_id: u16) -> &'static str {
    use id::*;
    match msg_id {
        HW_DISCONNECT => "HW_DISCONNECT",
        HW_REQ_INFO => "HW_REQ_INFO",
        HW_GET_INFO => "HW_GET_INFO",
        HW_START_UPDATEMSGS => "HW_START_UPDATEMSGS",
        HW_STOP_UPDATEMSGS => "HW_STOP_UPDATEMSGS",
        HW_NO_FLASH_PROGRAMMING => "HW_NO_FLASH_PROGRAMMING",
        HW_RESPONSE => "HW_RESPONSE",
        HW_RICHRESPONSE => "HW_RICHRESPONSE",
        MOD_SET_CHANENABLESTATE => "MOD_SET_CHANENABLESTATE",
        MOD_REQ_CHANENABLESTATE => "MOD_REQ_CHANENABLESTATE",
        MOD_GET_CHANENABLESTATE => "MOD_GET_CHANENABLESTATE",
        MOT_SET_POSCOUNTER => "MOT_SET_POSCOUNTER",
        MOT_REQ_POSCOUNTER => "MOT_REQ_POSCOUNTER",
        MOT_GET_POSCOUNTER => "MOT_GET_POSCOUNTER",
        MOT_SET_VELPARAMS => "MOT_SET_VELPARAMS",
        MOT_REQ_VELPARAMS => "MOT_REQ_VELPARAMS",
        MOT_GET_VELPARAMS => "MOT_GET_VELPARAMS",
        MOT_SET_HOMEPARAMS => "MOT_SET_HOMEPARAMS",
        MOT_REQ_HOMEPARAMS => "MOT_REQ_HOMEPARAMS",
        MOT_GET_HOMEPARAMS => "MOT_GET_HOMEPARAMS",
        MOT_MOVE_HOME => "MOT_MOVE_HOME",
        MOT_MOVE_HOMED => "MOT_MOVE_HOMED",
        MOT_MOVE_RELATIVE => "MOT_MOVE_RELATIVE",
        MOT_MOVE_ABSOLUTE => "MOT_MOVE_ABSOLUTE",
        MOT_MOVE_COMPLETED => "MOT_MOVE_COMPLETED",
        MOT_MOVE_STOP => "MOT_MOVE_STOP",
        MOT_MOVE_STOPPED => "MOT_MOVE_STOPPED",
        MOT_REQ_DCSTATUSUPDATE => "MOT_REQ_DCSTATUSUPDATE",
        MOT_GET_DCSTATUSUPDATE => "MOT_GET_DCSTATUSUPDATE",
        MOT_ACK_DCSTATUSUPDATE => "MOT_ACK_DCSTATUSUPDATE",
        _ => "?",
    }
}

/// Encodes one frame into its wire bytes.
pub fn encode(frame: &Frame) -> Vec<u8> {
    use Message::*;
    let (p1, p2): (u8, u8) = match &frame.msg {
        ModSetChanEnableState { chan, enabled } | ModGetChanEnableState { chan, enabled } => {
            (*chan, if *enabled { 0x01 } else { 0x02 })
        }
        ModReqChanEnableState { chan }
        | MotReqPosCounter { chan }
        | MotReqVelParams { chan }
        | MotReqHomeParams { chan }
        | MotMoveHome { chan }
        | MotMoveHomed { chan }
        | MotReqDcStatusUpdate { chan } => (*chan, 0),
        MotMoveStop { chan, mode } => (
            *chan,
            match mode {
                StopMode::Immediate => 0x01,
                StopMode::Profiled => 0x02,
            },
        ),
        _ => (0, 0),
    };
    let mut data = Vec::new();
    match &frame.msg {
        HwGetInfo(info) => {
            data.extend_from_slice(&info.serial.to_le_bytes());
            data.extend_from_slice(&info.model);
            data.extend_from_slice(&info.hw_type.to_le_bytes());
            data.extend_from_slice(&info.firmware);
            data.extend_from_slice(&info.notes);
            data.extend_from_slice(&[0u8; 12]);
            data.extend_from_slice(&info.hw_version.to_le_bytes());
            data.extend_from_slice(&info.mod_state.to_le_bytes());
            data.extend_from_slice(&info.channels.to_le_bytes());
        }
        HwRichResponse(r) => {
            data.extend_from_slice(&r.msg_ident.to_le_bytes());
            data.extend_from_slice(&r.code.to_le_bytes());
            data.extend_from_slice(&r.notes);
        }
        MotSetPosCounter { chan, position }
        | MotGetPosCounter { chan, position }
        | MotMoveAbsolute { chan, position } => {
            data.extend_from_slice(&chan.to_le_bytes());
            data.extend_from_slice(&position.to_le_bytes());
        }
        MotMoveRelative { chan, distance } => {
            data.extend_from_slice(&chan.to_le_bytes());
            data.extend_from_slice(&distance.to_le_bytes());
        }
        MotSetVelParams(v) | MotGetVelParams(v) => {
            data.extend_from_slice(&v.chan.to_le_bytes());
            data.extend_from_slice(&v.min_velocity.to_le_bytes());
            data.extend_from_slice(&v.acceleration.to_le_bytes());
            data.extend_from_slice(&v.max_velocity.to_le_bytes());
        }
        MotSetHomeParams(h) | MotGetHomeParams(h) => {
            data.extend_from_slice(&h.chan.to_le_bytes());
            data.extend_from_slice(&h.direction.to_le_bytes());
            data.extend_from_slice(&h.limit_switch.to_le_bytes());
            data.extend_from_slice(&h.velocity.to_le_bytes());
            data.extend_from_slice(&h.offset.to_le_bytes());
        }
        MotMoveCompleted(s) | MotMoveStopped(s) | MotGetDcStatusUpdate(s) => {
            data.extend_from_slice(&s.chan.to_le_bytes());
            data.extend_from_slice(&s.position.to_le_bytes());
            data.extend_from_slice(&s.velocity.to_le_bytes());
            data.extend_from_slice(&s.reserved.to_le_bytes());
            data.extend_from_slice(&s.status.to_le_bytes());
        }
        _ => {}
    }
    let id = frame.msg.id().to_le_bytes();
    let mut out = Vec::with_capacity(HEADER_LEN + data.len());
    out.extend_from_slice(&id);
    if data.is_empty() {
        out.extend_from_slice(&[p1, p2, frame.dest & !LONG_FLAG, frame.src]);
    } else {
        let len = u16::try_from(data.len()).expect("APT payloads are at most 84 bytes");
        out.extend_from_slice(&len.to_le_bytes());
        out.extend_from_slice(&[frame.dest | LONG_FLAG, frame.src]);
        out.extend_from_slice(&data);
    }
    out
}

/// Little-endian field reader over a payload whose length was already checked.
struct Fields<'a> {
    data: &'a [u8],
    at: usize,
}

impl<'a> Fields<'a> {
    fn take<const N: usize>(&mut self) -> [u8; N] {
        let mut out = [0u8; N];
        out.copy_from_slice(&self.data[self.at..self.at + N]);
        self.at += N;
        out
    }
    fn u16(&mut self) -> u16 {
        u16::from_le_bytes(self.take())
    }
    fn i32(&mut self) -> i32 {
        i32::from_le_bytes(self.take())
    }
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.take())
    }
    fn dc_status(&mut self) -> DcStatus {
        DcStatus {
            chan: self.u16(),
            position: self.i32(),
            velocity: self.u16(),
            reserved: self.u16(),
            status: self.u32(),
        }
    }
    fn vel_params(&mut self) -> VelParams {
        VelParams {
            chan: self.u16(),
            min_velocity: self.i32(),
            acceleration: self.i32(),
            max_velocity: self.i32(),
        }
    }
    fn home_params(&mut self) -> HomeParams {
        HomeParams {
            chan: self.u16(),
            direction: self.u16(),
            limit_switch: self.u16(),
            velocity: self.i32(),
            offset: self.i32(),
        }
    }
}

fn enable_byte(b: u8) -> Option<bool> {
    match b {
        0x01 => Some(true),
        0x02 => Some(false),
        _ => None,
    }
}

/// Decodes the frame at the start of `buf`, as heard by `side`.
///
/// Never panics, whatever the bytes. A frame is accepted only if its id is known, its
/// short/long flag and payload length are those the id requires, its addresses are plausible
/// for `side`, and enumerated parameter bytes hold a defined value; otherwise the first byte
/// is declared garbage so the caller can slide forward one byte and look again.
pub fn decode(buf: &[u8], side: Side) -> Decoded {
    if buf.len() < 2 {
        return Decoded::Incomplete;
    }
    let msg_id = u16::from_le_bytes([buf[0], buf[1]]);
    let Some(shape) = shape_of(msg_id) else {
        return Decoded::Garbage(1);
    };
    if buf.len() < HEADER_LEN {
        // Check what we can already see so that garbage is dropped without waiting.
        if let (Shape::Long(len), true) = (shape, buf.len() >= 4)
            && usize::from(u16::from_le_bytes([buf[2], buf[3]])) != len
        {
            return Decoded::Garbage(1);
        }
        if buf.len() >= 5 {
            let long_flag = buf[4] & LONG_FLAG != 0;
            if long_flag != matches!(shape, Shape::Long(_)) {
                return Decoded::Garbage(1);
            }
        }
        return Decoded::Incomplete;
    }
    let (p1, p2, dest_byte, src) = (buf[2], buf[3], buf[4], buf[5]);
    let long_flag = dest_byte & LONG_FLAG != 0;
    let dest = dest_byte & !LONG_FLAG;
    if !side.accepts(dest, src) {
        return Decoded::Garbage(1);
    }
    let payload_len = match shape {
        Shape::Short if !long_flag => 0,
        Shape::Long(len) if long_flag && usize::from(u16::from_le_bytes([p1, p2])) == len => len,
        _ => return Decoded::Garbage(1),
    };
    let total = HEADER_LEN + payload_len;
    if buf.len() < total {
        return Decoded::Incomplete;
    }
    let mut f = Fields {
        data: &buf[HEADER_LEN..total],
        at: 0,
    };
    use Message::*;
    let msg = match msg_id {
        id::HW_DISCONNECT => HwDisconnect,
        id::HW_REQ_INFO => HwReqInfo,
        id::HW_START_UPDATEMSGS => HwStartUpdateMsgs,
        id::HW_STOP_UPDATEMSGS => HwStopUpdateMsgs,
        id::HW_NO_FLASH_PROGRAMMING => HwNoFlashProgramming,
        id::HW_RESPONSE => HwResponse,
        id::MOT_ACK_DCSTATUSUPDATE => MotAckDcStatusUpdate,
        id::MOD_SET_CHANENABLESTATE | id::MOD_GET_CHANENABLESTATE => {
            let Some(enabled) = enable_byte(p2) else {
                return Decoded::Garbage(1);
            };
            if msg_id == id::MOD_SET_CHANENABLESTATE {
                ModSetChanEnableState { chan: p1, enabled }
            } else {
                ModGetChanEnableState { chan: p1, enabled }
            }
        }
        id::MOD_REQ_CHANENABLESTATE => ModReqChanEnableState { chan: p1 },
        id::MOT_REQ_POSCOUNTER => MotReqPosCounter { chan: p1 },
        id::MOT_REQ_VELPARAMS => MotReqVelParams { chan: p1 },
        id::MOT_REQ_HOMEPARAMS => MotReqHomeParams { chan: p1 },
        id::MOT_MOVE_HOME => MotMoveHome { chan: p1 },
        id::MOT_MOVE_HOMED => MotMoveHomed { chan: p1 },
        id::MOT_REQ_DCSTATUSUPDATE => MotReqDcStatusUpdate { chan: p1 },
        id::MOT_MOVE_STOP => {
            let mode = match p2 {
                0x01 => StopMode::Immediate,
                0x02 => StopMode::Profiled,
                _ => return Decoded::Garbage(1),
            };
            MotMoveStop { chan: p1, mode }
        }
        id::HW_GET_INFO => {
            let serial = f.u32();
            let model = f.take::<8>();
            let hw_type = f.u16();
            let firmware = f.take::<4>();
            let notes = f.take::<48>();
            let _spare = f.take::<12>();
            HwGetInfo(Box::new(HwInfoPayload {
                serial,
                model,
                hw_type,
                firmware,
                notes,
                hw_version: f.u16(),
                mod_state: f.u16(),
                channels: f.u16(),
            }))
        }
        id::HW_RICHRESPONSE => HwRichResponse(Box::new(RichResponse {
            msg_ident: f.u16(),
            code: f.u16(),
            notes: f.take::<64>(),
        })),
        id::MOT_SET_POSCOUNTER => MotSetPosCounter {
            chan: f.u16(),
            position: f.i32(),
        },
        id::MOT_GET_POSCOUNTER => MotGetPosCounter {
            chan: f.u16(),
            position: f.i32(),
        },
        id::MOT_MOVE_ABSOLUTE => MotMoveAbsolute {
            chan: f.u16(),
            position: f.i32(),
        },
        id::MOT_MOVE_RELATIVE => MotMoveRelative {
            chan: f.u16(),
            distance: f.i32(),
        },
        id::MOT_SET_VELPARAMS => MotSetVelParams(f.vel_params()),
        id::MOT_GET_VELPARAMS => MotGetVelParams(f.vel_params()),
        id::MOT_SET_HOMEPARAMS => MotSetHomeParams(f.home_params()),
        id::MOT_GET_HOMEPARAMS => MotGetHomeParams(f.home_params()),
        id::MOT_MOVE_COMPLETED => MotMoveCompleted(f.dc_status()),
        id::MOT_MOVE_STOPPED => MotMoveStopped(f.dc_status()),
        id::MOT_GET_DCSTATUSUPDATE => MotGetDcStatusUpdate(f.dc_status()),
        _ => return Decoded::Garbage(1),
    };
    Decoded::Message(Frame { dest, src, msg }, total)
}

/// Turns a fixed-size, NUL-padded text field of the protocol into a string.
pub fn text_field(bytes: &[u8]) -> String {
    let end = bytes.iter().position(|&b| b == 0).unwrap_or(bytes.len());
    String::from_utf8_lossy(&bytes[..end]).trim().to_string()
}

/// Fills a fixed-size text field from a string, truncating and NUL-padding.
pub fn to_text_field<const N: usize>(s: &str) -> [u8; N] {
    let mut out = [0u8; N];
    for (o, b) in out.iter_mut().zip(s.bytes()) {
        *o = b;
    }
    out
}

/// A byte buffer that accumulates received bytes and yields decoded frames, skipping garbage.
/// The transport and the emulator share it.
#[derive(Debug)]
pub struct FrameBuffer {
    side: Side,
    buf: Vec<u8>,
    skipped: u64,
}

impl FrameBuffer {
    pub fn new(side: Side) -> FrameBuffer {
        FrameBuffer {
            side,
            buf: Vec::with_capacity(256),
            skipped: 0,
        }
    }

    /// Appends received bytes.
    pub fn extend(&mut self, bytes: &[u8]) {
        self.buf.extend_from_slice(bytes);
    }

    /// The next whole frame, if the buffer holds one; garbage in front of it is dropped and
    /// counted in [`FrameBuffer::skipped`].
    pub fn next_frame(&mut self) -> Option<Frame> {
        loop {
            match decode(&self.buf, self.side) {
                Decoded::Message(frame, used) => {
                    self.buf.drain(..used);
                    return Some(frame);
                }
                Decoded::Incomplete => return None,
                Decoded::Garbage(n) => {
                    self.buf.drain(..n);
                    self.skipped += n as u64;
                }
            }
        }
    }

    /// Bytes discarded as garbage so far.
    pub fn skipped(&self) -> u64 {
        self.skipped
    }

    /// Drops everything buffered (after a purge or a reconnect).
    pub fn clear(&mut self) {
        self.buf.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn move_home_matches_protocol_example() {
        // The protocol document's example: MOVE_HOME to 0x50 from 0x01 for channel 1.
        let bytes = encode(&Frame::to_controller(Message::MotMoveHome { chan: 1 }));
        assert_eq!(bytes, [0x43, 0x04, 0x01, 0x00, 0x50, 0x01]);
    }

    #[test]
    fn move_absolute_matches_protocol_layout() {
        let bytes = encode(&Frame::to_controller(Message::MotMoveAbsolute {
            chan: 1,
            position: 2048,
        }));
        assert_eq!(
            bytes,
            [
                0x53, 0x04, 0x06, 0x00, 0xD0, 0x01, 0x01, 0x00, 0x00, 0x08, 0x00, 0x00
            ]
        );
    }

    #[test]
    fn status_update_fields_decode_from_hand_made_bytes() {
        // GET_DCSTATUSUPDATE, 14 bytes: chan 1, position -1000, velocity 7, reserved 0,
        // status HOMED | ENABLED; source 0x00 as some units send.
        let mut bytes = vec![0x91, 0x04, 14, 0, 0x81, 0x00];
        bytes.extend_from_slice(&1u16.to_le_bytes());
        bytes.extend_from_slice(&(-1000i32).to_le_bytes());
        bytes.extend_from_slice(&7u16.to_le_bytes());
        bytes.extend_from_slice(&0u16.to_le_bytes());
        bytes.extend_from_slice(&0x8000_0400u32.to_le_bytes());
        let Decoded::Message(frame, used) = decode(&bytes, Side::Host) else {
            panic!("valid status frame not decoded");
        };
        assert_eq!(used, 20);
        assert_eq!(frame.src, 0x00);
        assert_eq!(
            frame.msg,
            Message::MotGetDcStatusUpdate(DcStatus {
                chan: 1,
                position: -1000,
                velocity: 7,
                reserved: 0,
                status: status_bits::HOMED | status_bits::ENABLED,
            })
        );
    }

    #[test]
    fn hw_get_info_is_84_bytes_with_fields_in_place() {
        let info = HwInfoPayload {
            serial: 83_000_123,
            model: to_text_field("TDC001"),
            hw_type: 16,
            firmware: [3, 0, 2, 0],
            notes: to_text_field("APT DC Motor Controller"),
            hw_version: 1,
            mod_state: 0,
            channels: 1,
        };
        let bytes = encode(&Frame::to_host(
            CONTROLLER,
            Message::HwGetInfo(Box::new(info)),
        ));
        assert_eq!(bytes.len(), 6 + 84);
        assert_eq!(&bytes[2..4], &[84, 0]);
        assert_eq!(&bytes[6..10], &83_000_123u32.to_le_bytes());
        assert_eq!(&bytes[10..16], b"TDC001");
        assert_eq!(&bytes[18..20], &16u16.to_le_bytes());
        assert_eq!(&bytes[20..24], &[3, 0, 2, 0]);
        assert_eq!(&bytes[6 + 84 - 2..], &[1, 0]);
    }

    #[test]
    fn incomplete_then_complete() {
        let bytes = encode(&Frame::to_host(
            CONTROLLER,
            Message::MotMoveCompleted(DcStatus {
                chan: 1,
                position: 5,
                velocity: 0,
                reserved: 0,
                status: 0,
            }),
        ));
        for cut in 0..bytes.len() {
            assert_eq!(
                decode(&bytes[..cut], Side::Host),
                Decoded::Incomplete,
                "cut {cut}"
            );
        }
        assert!(matches!(
            decode(&bytes, Side::Host),
            Decoded::Message(_, 20)
        ));
    }

    #[test]
    fn wrong_side_addresses_are_garbage() {
        let to_ctrl = encode(&Frame::to_controller(Message::HwReqInfo));
        assert_eq!(decode(&to_ctrl, Side::Host), Decoded::Garbage(1));
        let to_host = encode(&Frame::to_host(CONTROLLER, Message::HwResponse));
        assert_eq!(decode(&to_host, Side::Controller), Decoded::Garbage(1));
        let mut odd_src = to_host.clone();
        odd_src[5] = 0x22;
        assert_eq!(decode(&odd_src, Side::Host), Decoded::Garbage(1));
    }

    #[test]
    fn long_frame_with_wrong_length_is_garbage() {
        let mut bytes = encode(&Frame::to_controller(Message::MotMoveAbsolute {
            chan: 1,
            position: 1,
        }));
        bytes[2] = 7;
        assert_eq!(decode(&bytes, Side::Controller), Decoded::Garbage(1));
    }

    fn arb_dc_status() -> impl Strategy<Value = DcStatus> {
        (
            any::<u16>(),
            any::<i32>(),
            any::<u16>(),
            any::<u16>(),
            any::<u32>(),
        )
            .prop_map(|(chan, position, velocity, reserved, status)| DcStatus {
                chan,
                position,
                velocity,
                reserved,
                status,
            })
    }

    fn arb_vel() -> impl Strategy<Value = VelParams> {
        (any::<u16>(), any::<i32>(), any::<i32>(), any::<i32>()).prop_map(
            |(chan, min_velocity, acceleration, max_velocity)| VelParams {
                chan,
                min_velocity,
                acceleration,
                max_velocity,
            },
        )
    }

    fn arb_home() -> impl Strategy<Value = HomeParams> {
        (
            any::<u16>(),
            any::<u16>(),
            any::<u16>(),
            any::<i32>(),
            any::<i32>(),
        )
            .prop_map(
                |(chan, direction, limit_switch, velocity, offset)| HomeParams {
                    chan,
                    direction,
                    limit_switch,
                    velocity,
                    offset,
                },
            )
    }

    fn arb_info() -> impl Strategy<Value = HwInfoPayload> {
        (
            any::<u32>(),
            any::<[u8; 8]>(),
            any::<u16>(),
            any::<[u8; 4]>(),
            proptest::collection::vec(any::<u8>(), 48),
            any::<(u16, u16, u16)>(),
        )
            .prop_map(|(serial, model, hw_type, firmware, notes, (hw, ms, ch))| {
                let mut n = [0u8; 48];
                n.copy_from_slice(&notes);
                HwInfoPayload {
                    serial,
                    model,
                    hw_type,
                    firmware,
                    notes: n,
                    hw_version: hw,
                    mod_state: ms,
                    channels: ch,
                }
            })
    }

    fn arb_rich() -> impl Strategy<Value = RichResponse> {
        (
            any::<u16>(),
            any::<u16>(),
            proptest::collection::vec(any::<u8>(), 64),
        )
            .prop_map(|(msg_ident, code, notes)| {
                let mut n = [0u8; 64];
                n.copy_from_slice(&notes);
                RichResponse {
                    msg_ident,
                    code,
                    notes: n,
                }
            })
    }

    /// Every message of the codec, with arbitrary field values.
    fn arb_message() -> impl Strategy<Value = Message> {
        use Message::*;
        let stop = prop_oneof![Just(StopMode::Immediate), Just(StopMode::Profiled)];
        prop_oneof![
            Just(HwDisconnect),
            Just(HwReqInfo),
            arb_info().prop_map(|i| HwGetInfo(Box::new(i))),
            Just(HwStartUpdateMsgs),
            Just(HwStopUpdateMsgs),
            Just(HwNoFlashProgramming),
            Just(HwResponse),
            arb_rich().prop_map(|r| HwRichResponse(Box::new(r))),
            (any::<u8>(), any::<bool>())
                .prop_map(|(chan, enabled)| ModSetChanEnableState { chan, enabled }),
            any::<u8>().prop_map(|chan| ModReqChanEnableState { chan }),
            (any::<u8>(), any::<bool>())
                .prop_map(|(chan, enabled)| ModGetChanEnableState { chan, enabled }),
            (any::<u16>(), any::<i32>())
                .prop_map(|(chan, position)| MotSetPosCounter { chan, position }),
            any::<u8>().prop_map(|chan| MotReqPosCounter { chan }),
            (any::<u16>(), any::<i32>())
                .prop_map(|(chan, position)| MotGetPosCounter { chan, position }),
            arb_vel().prop_map(MotSetVelParams),
            any::<u8>().prop_map(|chan| MotReqVelParams { chan }),
            arb_vel().prop_map(MotGetVelParams),
            arb_home().prop_map(MotSetHomeParams),
            any::<u8>().prop_map(|chan| MotReqHomeParams { chan }),
            arb_home().prop_map(MotGetHomeParams),
            any::<u8>().prop_map(|chan| MotMoveHome { chan }),
            any::<u8>().prop_map(|chan| MotMoveHomed { chan }),
            (any::<u16>(), any::<i32>())
                .prop_map(|(chan, distance)| MotMoveRelative { chan, distance }),
            (any::<u16>(), any::<i32>())
                .prop_map(|(chan, position)| MotMoveAbsolute { chan, position }),
            arb_dc_status().prop_map(MotMoveCompleted),
            (any::<u8>(), stop).prop_map(|(chan, mode)| MotMoveStop { chan, mode }),
            arb_dc_status().prop_map(MotMoveStopped),
            any::<u8>().prop_map(|chan| MotReqDcStatusUpdate { chan }),
            arb_dc_status().prop_map(MotGetDcStatusUpdate),
            Just(MotAckDcStatusUpdate),
        ]
    }

    /// A frame as either side would send it.
    fn arb_frame() -> impl Strategy<Value = (Frame, Side)> {
        (arb_message(), 0u8..3).prop_map(|(msg, who)| match who {
            0 => (Frame::to_controller(msg), Side::Controller),
            1 => (Frame::to_host(CONTROLLER, msg), Side::Host),
            _ => (Frame::to_host(CONTROLLER_ALT, msg), Side::Host),
        })
    }

    proptest! {
        // Shrunk failures are kept under tests/data (the crate's top level is fixed).
        #![proptest_config(ProptestConfig {
            failure_persistence: Some(Box::new(
                proptest::test_runner::FileFailurePersistence::Direct(
                    "tests/data/proptest/motor-codec.txt",
                ),
            )),
            ..ProptestConfig::with_cases(512)
        })]

        #[test]
        fn encode_then_decode_round_trips((frame, side) in arb_frame()) {
            let bytes = encode(&frame);
            prop_assert_eq!(decode(&bytes, side), Decoded::Message(frame.clone(), bytes.len()));
            // A frame followed by more bytes decodes the same and consumes only itself.
            let mut longer = bytes.clone();
            longer.extend_from_slice(&[0xFF; 9]);
            prop_assert_eq!(decode(&longer, side), Decoded::Message(frame, bytes.len()));
        }

        #[test]
        fn decoder_never_panics_and_always_progresses(
            bytes in proptest::collection::vec(any::<u8>(), 0..400),
            host in any::<bool>(),
        ) {
            let side = if host { Side::Host } else { Side::Controller };
            let mut rest: &[u8] = &bytes;
            loop {
                match decode(rest, side) {
                    Decoded::Message(_, used) => {
                        prop_assert!(used >= HEADER_LEN && used <= rest.len());
                        rest = &rest[used..];
                    }
                    Decoded::Garbage(n) => {
                        prop_assert!(n >= 1 && n <= rest.len());
                        rest = &rest[n..];
                    }
                    Decoded::Incomplete => break,
                }
            }
            prop_assert!(rest.len() < HEADER_LEN + 84);
        }

        /// Valid frames separated by runs of garbage: every frame after the garbage is
        /// recovered in order. Garbage is made of bytes that can never start a frame header
        /// (0xFF is not the low byte of any known id) or of a frame truncated in the middle,
        /// which is what a dropped byte on the wire produces.
        #[test]
        fn decoder_recovers_frames_after_garbage(
            frames in proptest::collection::vec(arb_message(), 1..12),
            junk in proptest::collection::vec((0usize..24, any::<bool>()), 12),
        ) {
            let mut stream = Vec::new();
            for (msg, (n, truncated_frame)) in frames.iter().zip(junk.iter()) {
                if *truncated_frame && *n > 0 {
                    // A frame with its tail missing, then 0xFF padding long enough that the
                    // missing bytes cannot be taken from the next good frame's header.
                    let mut cut = encode(&Frame::to_host(CONTROLLER, msg.clone()));
                    cut.truncate(cut.len().min(*n).min(HEADER_LEN - 1));
                    stream.extend_from_slice(&cut);
                    stream.extend_from_slice(&[0xFF; 90]);
                } else {
                    stream.extend(std::iter::repeat_n(0xFFu8, *n));
                }
                stream.extend_from_slice(&encode(&Frame::to_host(CONTROLLER, msg.clone())));
            }
            let mut fb = FrameBuffer::new(Side::Host);
            // Feed in small chunks, as a serial port delivers them.
            let mut got = Vec::new();
            for chunk in stream.chunks(7) {
                fb.extend(chunk);
                while let Some(f) = fb.next_frame() {
                    got.push(f.msg);
                }
            }
            prop_assert_eq!(got, frames);
        }
    }
}
