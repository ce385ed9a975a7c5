//! The serial transport: owns the port, frames bytes with the [`codec`](super::codec) and bounds
//! every write with a timeout.
//!
//! [`Transport::open`] follows the protocol document's connect sequence for the FTDI chip inside
//! the controller: 115200 baud, 8 data bits, 1 stop bit, no parity, RTS/CTS flow control;
//! wait 50 ms, purge both directions, wait 50 ms, then toggle RTS (low, then asserted). A
//! pseudo-terminal (the emulator) refuses the modem-line ioctl; that is logged and ignored.
//! [`Transport::recv`] is cancel-safe, so the device actor can `select!` on it.

use super::codec::{Frame, FrameBuffer, Message, Side, encode};
use super::error::TransportError;
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio_serial::{SerialPort, SerialPortBuilderExt, SerialStream};

/// Baud rate of every APT controller on USB.
pub const BAUD: u32 = 115_200;
const PURGE_DWELL: Duration = Duration::from_millis(50);

/// An open APT link from the host side.
pub struct Transport {
    port: String,
    stream: SerialStream,
    frames: FrameBuffer,
    write_timeout: Duration,
}

impl std::fmt::Debug for Transport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Transport")
            .field("port", &self.port)
            .finish_non_exhaustive()
    }
}

impl Transport {
    /// Opens and prepares the port. Must run inside a tokio runtime.
    pub async fn open(port: &str, write_timeout: Duration) -> Result<Transport, TransportError> {
        let mut stream = tokio_serial::new(port, BAUD)
            .data_bits(tokio_serial::DataBits::Eight)
            .stop_bits(tokio_serial::StopBits::One)
            .parity(tokio_serial::Parity::None)
            .flow_control(tokio_serial::FlowControl::Hardware)
            .open_native_async()
            .map_err(|source| TransportError::Open {
                port: port.to_string(),
                source,
            })?;
        tokio::time::sleep(PURGE_DWELL).await;
        purge(&stream, port);
        tokio::time::sleep(PURGE_DWELL).await;
        for level in [false, true] {
            if let Err(e) = stream.write_request_to_send(level) {
                // Pseudo-terminals have no modem lines; a real FTDI port does.
                tracing::debug!(port, error = %e, "cannot set RTS (pseudo-terminal?), continuing");
                break;
            }
        }
        // Anything that arrived during the dwell is from before this session.
        purge(&stream, port);
        Ok(Transport {
            port: port.to_string(),
            stream,
            frames: FrameBuffer::new(Side::Host),
            write_timeout,
        })
    }

    /// The port path this transport was opened on.
    pub fn port(&self) -> &str {
        &self.port
    }

    /// Writes one message to the controller (destination 0x50, source 0x01).
    pub async fn send(&mut self, msg: &Message) -> Result<(), TransportError> {
        let bytes = encode(&Frame::to_controller(msg.clone()));
        tracing::trace!(port = %self.port, msg = msg.name(), "send");
        let write = async {
            self.stream.write_all(&bytes).await?;
            self.stream.flush().await
        };
        match tokio::time::timeout(self.write_timeout, write).await {
            Ok(Ok(())) => Ok(()),
            Ok(Err(source)) => Err(TransportError::Io {
                port: self.port.clone(),
                op: "write",
                source,
            }),
            Err(_) => Err(TransportError::WriteTimeout {
                port: self.port.clone(),
                msg: msg.name(),
                after: self.write_timeout,
            }),
        }
    }

    /// The next whole frame from the controller. Cancel-safe: bytes already read stay buffered.
    pub async fn recv(&mut self) -> Result<Frame, TransportError> {
        let mut chunk = [0u8; 256];
        loop {
            if let Some(frame) = self.frames.next_frame() {
                tracing::trace!(port = %self.port, msg = frame.msg.name(), "recv");
                return Ok(frame);
            }
            let n = self
                .stream
                .read(&mut chunk)
                .await
                .map_err(|source| TransportError::Io {
                    port: self.port.clone(),
                    op: "read",
                    source,
                })?;
            if n == 0 {
                return Err(TransportError::Closed {
                    port: self.port.clone(),
                });
            }
            self.frames.extend(&chunk[..n]);
        }
    }

    /// Bytes the decoder has thrown away as garbage since the port was opened.
    pub fn garbage_bytes(&self) -> u64 {
        self.frames.skipped()
    }
}

/// Discards both directions' buffers. A port that refuses (some pseudo-terminals) is logged
/// and used anyway: stale bytes are then skipped by the decoder as garbage or ignored as
/// unsolicited frames.
fn purge(stream: &SerialStream, port: &str) {
    if let Err(e) = stream.clear(tokio_serial::ClearBuffer::All) {
        tracing::debug!(port, error = %e, "cannot purge the port, continuing");
    }
}
