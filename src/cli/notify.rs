//! systemd's notify protocol for `gonio serve` under `Type=notify`: `READY=1` once the socket
//! is bound and the workers run, `WATCHDOG=1` while the service is healthy, `STOPPING=1` when
//! shutdown begins. Written over the `NOTIFY_SOCKET` unix datagram socket directly (the
//! protocol is one datagram of `KEY=VALUE` lines; a path, or `@name` for the abstract
//! namespace), so no extra crate is needed.
//!
//! The watchdog pings only after the database answered within half the interval, from a task
//! on the async runtime: a wedged runtime or database stops the pings and systemd restarts
//! the service (`WatchdogSec=` in deploy/gonio.service).

use std::io;
use std::os::unix::net::{SocketAddr, UnixDatagram};
use std::time::Duration;

/// A connection to the service manager's notify socket.
#[derive(Debug)]
pub struct Notifier {
    sock: UnixDatagram,
    addr: SocketAddr,
}

impl Notifier {
    /// From `$NOTIFY_SOCKET`; `None` when not started by a service manager.
    pub fn from_env() -> io::Result<Option<Notifier>> {
        match std::env::var_os("NOTIFY_SOCKET") {
            Some(p) if !p.is_empty() => Notifier::new(&p.to_string_lossy()).map(Some),
            _ => Ok(None),
        }
    }

    /// For the socket `path` (`@name`: the Linux abstract namespace).
    pub fn new(path: &str) -> io::Result<Notifier> {
        let addr = match path.strip_prefix('@') {
            #[cfg(target_os = "linux")]
            Some(name) => {
                use std::os::linux::net::SocketAddrExt;
                SocketAddr::from_abstract_name(name.as_bytes())?
            }
            #[cfg(not(target_os = "linux"))]
            Some(_) => {
                return Err(io::Error::new(
                    io::ErrorKind::Unsupported,
                    "abstract notify sockets need Linux",
                ));
            }
            None => SocketAddr::from_pathname(path)?,
        };
        Ok(Notifier {
            sock: UnixDatagram::unbound()?,
            addr,
        })
    }

    /// Sends one state message, e.g. `READY=1`.
    pub fn notify(&self, state: &str) -> io::Result<()> {
        self.sock
            .send_to_addr(state.as_bytes(), &self.addr)
            .map(|_| ())
    }
}

/// The ping interval systemd asks for: half of `WATCHDOG_USEC`, when `WATCHDOG_PID` is unset or
/// names this process.
pub fn watchdog_interval(usec: Option<&str>, pid: Option<&str>, own_pid: u32) -> Option<Duration> {
    if let Some(p) = pid
        && p.trim().parse::<u32>().ok() != Some(own_pid)
    {
        return None;
    }
    let us: u64 = usec?.trim().parse().ok().filter(|&u| u > 0)?;
    Some(Duration::from_micros(us / 2))
}

/// [`watchdog_interval`] from the environment.
pub fn watchdog_from_env() -> Option<Duration> {
    let get = |k| std::env::var(k).ok();
    watchdog_interval(
        get("WATCHDOG_USEC").as_deref(),
        get("WATCHDOG_PID").as_deref(),
        std::process::id(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_reach_a_fake_notify_socket() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("notify.sock");
        let manager = UnixDatagram::bind(&path).unwrap();
        manager
            .set_read_timeout(Some(Duration::from_secs(5)))
            .unwrap();
        let n = Notifier::new(path.to_str().unwrap()).unwrap();
        n.notify("READY=1").unwrap();
        n.notify("WATCHDOG=1").unwrap();
        let mut buf = [0u8; 64];
        let k = manager.recv(&mut buf).unwrap();
        assert_eq!(&buf[..k], b"READY=1");
        let k = manager.recv(&mut buf).unwrap();
        assert_eq!(&buf[..k], b"WATCHDOG=1");
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn abstract_sockets_are_addressed_with_an_at_sign() {
        use std::os::linux::net::SocketAddrExt;
        let name = format!("gonio-notify-test-{}", std::process::id());
        let manager =
            UnixDatagram::bind_addr(&SocketAddr::from_abstract_name(name.as_bytes()).unwrap())
                .unwrap();
        manager
            .set_read_timeout(Some(Duration::from_secs(5)))
            .unwrap();
        Notifier::new(&format!("@{name}"))
            .unwrap()
            .notify("STOPPING=1")
            .unwrap();
        let mut buf = [0u8; 64];
        let k = manager.recv(&mut buf).unwrap();
        assert_eq!(&buf[..k], b"STOPPING=1");
    }

    #[test]
    fn the_watchdog_interval_is_half_of_watchdog_usec_for_this_pid_only() {
        assert_eq!(
            watchdog_interval(Some("30000000"), None, 7),
            Some(Duration::from_secs(15))
        );
        assert_eq!(
            watchdog_interval(Some("30000000"), Some("7"), 7),
            Some(Duration::from_secs(15))
        );
        assert_eq!(watchdog_interval(Some("30000000"), Some("8"), 7), None);
        assert_eq!(watchdog_interval(None, None, 7), None);
        assert_eq!(watchdog_interval(Some("0"), None, 7), None);
        assert_eq!(watchdog_interval(Some("x"), None, 7), None);
    }
}
