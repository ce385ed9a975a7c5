//! The serial ports of this machine, so a user finds the TDC001 without guessing `/dev/ttyUSB*`.
//!
//! [`list`] asks `serialport` for the ports and turns each into a [`PortInfo`]
//! ([`PortInfo::from_serialport`], pure), marking the ones whose USB ids are the TDC001's
//! ([`is_tdc001`]). `serialport` is built without libudev (which lab machines need not have):
//! on Linux it then walks `/sys/class/tty` itself, follows each `device` link to the USB
//! interface and reads `idVendor`, `idProduct`, `serial`, `manufacturer` and `product` from the
//! interface's parent, the USB device; ports without a device (virtual consoles, PTYs) are left
//! out. So the USB attributes arrive without our own sysfs reader.

use serde::Serialize;
use std::path::Path;

/// USB vendor id of the TDC001: FTDI, whose chip it uses.
pub const TDC001_VID: u16 = 0x0403;
/// USB product id Thorlabs gave the TDC001 (the APT DC motor controller).
pub const TDC001_PID: u16 = 0xfaf0;

/// What kind of port the system reports.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum PortKind {
    Usb,
    Pci,
    Bluetooth,
    Unknown,
}

/// One serial port.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PortInfo {
    /// Device path to pass as `--port` or `motor.port`, e.g. `/dev/ttyUSB0`.
    pub port: String,
    pub kind: PortKind,
    /// USB vendor and product id as four lowercase hex digits (`0403`, `faf0`); USB ports only.
    pub vid: Option<String>,
    pub pid: Option<String>,
    /// The USB serial number (for a TDC001, the controller's serial, e.g. `83812345`).
    pub serial_number: Option<String>,
    pub manufacturer: Option<String>,
    pub product: Option<String>,
    /// True when vid:pid is the TDC001's 0403:faf0.
    pub tdc001: bool,
}

/// Why the ports cannot be listed.
#[derive(Debug, thiserror::Error)]
pub enum PortsError {
    #[error(
        "cannot list serial ports: {0} is missing (is sysfs mounted?); give the port with --port"
    )]
    NoSysfs(&'static str),
    #[error("cannot list serial ports: {0}")]
    Enumerate(#[from] serialport::Error),
}

/// Whether a USB vendor/product id pair is the TDC001's.
pub fn is_tdc001(vid: u16, pid: u16) -> bool {
    (vid, pid) == (TDC001_VID, TDC001_PID)
}

impl PortInfo {
    /// The view of one port `serialport` reported.
    pub fn from_serialport(p: serialport::SerialPortInfo) -> PortInfo {
        let mut info = PortInfo {
            port: p.port_name,
            kind: PortKind::Unknown,
            vid: None,
            pid: None,
            serial_number: None,
            manufacturer: None,
            product: None,
            tdc001: false,
        };
        match p.port_type {
            serialport::SerialPortType::UsbPort(usb) => {
                info.kind = PortKind::Usb;
                info.vid = Some(format!("{:04x}", usb.vid));
                info.pid = Some(format!("{:04x}", usb.pid));
                info.tdc001 = is_tdc001(usb.vid, usb.pid);
                // Descriptors may be absent or blank; an empty string says nothing.
                let text = |s: Option<String>| s.filter(|s| !s.trim().is_empty());
                info.serial_number = text(usb.serial_number);
                info.manufacturer = text(usb.manufacturer);
                info.product = text(usb.product);
            }
            serialport::SerialPortType::PciPort => info.kind = PortKind::Pci,
            serialport::SerialPortType::BluetoothPort => info.kind = PortKind::Bluetooth,
            serialport::SerialPortType::Unknown => {}
        }
        info
    }

    /// One line for people: path, ids, descriptors, and the TDC001 mark.
    pub fn describe(&self) -> String {
        let mut s = self.port.clone();
        if let (Some(v), Some(p)) = (&self.vid, &self.pid) {
            s.push_str(&format!("  usb {v}:{p}"));
        } else {
            s.push_str(&format!("  {:?}", self.kind).to_lowercase());
        }
        for (label, value) in [
            ("serial", &self.serial_number),
            ("manufacturer", &self.manufacturer),
            ("product", &self.product),
        ] {
            if let Some(v) = value {
                s.push_str(&format!("  {label} {v:?}"));
            }
        }
        if self.tdc001 {
            s.push_str("  <- Thorlabs TDC001");
        }
        s
    }
}

/// Where `serialport` looks on Linux; its enumeration panics when this is missing, so it is
/// checked first.
#[cfg(target_os = "linux")]
const SYSFS_TTY: &str = "/sys/class/tty";

/// Every serial port the system reports, TDC001s first, then by path. Blocking (it reads
/// sysfs): call from a blocking context.
pub fn list() -> Result<Vec<PortInfo>, PortsError> {
    #[cfg(target_os = "linux")]
    if !Path::new(SYSFS_TTY).is_dir() {
        return Err(PortsError::NoSysfs(SYSFS_TTY));
    }
    let mut ports: Vec<PortInfo> = serialport::available_ports()?
        .into_iter()
        .map(PortInfo::from_serialport)
        .collect();
    sort(&mut ports);
    Ok(ports)
}

fn sort(ports: &mut [PortInfo]) {
    ports.sort_by(|a, b| b.tdc001.cmp(&a.tdc001).then_with(|| a.port.cmp(&b.port)));
}

#[cfg(test)]
mod tests {
    use super::*;
    use serialport::{SerialPortInfo, SerialPortType, UsbPortInfo};

    fn usb(name: &str, vid: u16, pid: u16, serial: Option<&str>) -> SerialPortInfo {
        SerialPortInfo {
            port_name: name.into(),
            port_type: SerialPortType::UsbPort(UsbPortInfo {
                vid,
                pid,
                serial_number: serial.map(String::from),
                manufacturer: Some("Thorlabs".into()),
                product: Some("APT DC Motor Controller".into()),
            }),
        }
    }

    #[test]
    fn the_tdc001_is_marked_by_its_usb_ids() {
        let p = PortInfo::from_serialport(usb("/dev/ttyUSB0", 0x0403, 0xfaf0, Some("83812345")));
        assert_eq!(p.kind, PortKind::Usb);
        assert_eq!(
            (p.vid.as_deref(), p.pid.as_deref()),
            (Some("0403"), Some("faf0"))
        );
        assert_eq!(p.serial_number.as_deref(), Some("83812345"));
        assert!(p.tdc001);
        assert!(p.describe().contains("usb 0403:faf0"), "{}", p.describe());
        assert!(p.describe().ends_with("<- Thorlabs TDC001"));
        // A plain FTDI cable (0403:6001) and another vendor's faf0 are not TDC001s.
        assert!(!PortInfo::from_serialport(usb("/dev/ttyUSB1", 0x0403, 0x6001, None)).tdc001);
        assert!(!PortInfo::from_serialport(usb("/dev/ttyACM0", 0x2341, 0xfaf0, None)).tdc001);
    }

    #[test]
    fn blank_descriptors_and_other_kinds_carry_no_usb_fields() {
        let p = PortInfo::from_serialport(usb("/dev/ttyUSB3", 0x0403, 0xfaf0, Some("  ")));
        assert_eq!(p.serial_number, None);
        let p = PortInfo::from_serialport(SerialPortInfo {
            port_name: "/dev/ttyS0".into(),
            port_type: SerialPortType::PciPort,
        });
        assert_eq!(p.kind, PortKind::Pci);
        assert_eq!((p.vid, p.pid, p.tdc001), (None, None, false));
        let json = serde_json::to_value(PortInfo::from_serialport(usb(
            "/dev/ttyUSB0",
            0x0403,
            0xfaf0,
            Some("83812345"),
        )))
        .unwrap();
        assert_eq!(json["kind"], "usb");
        assert_eq!(json["vid"], "0403");
        assert_eq!(json["tdc001"], true);
    }

    #[test]
    fn tdc001s_come_first_then_paths_in_order() {
        let mut ports: Vec<PortInfo> = [
            usb("/dev/ttyUSB2", 0x0403, 0x6001, None),
            usb("/dev/ttyUSB1", 0x0403, 0xfaf0, Some("2")),
            usb("/dev/ttyACM0", 0x2341, 0x0043, None),
            usb("/dev/ttyUSB0", 0x0403, 0xfaf0, Some("1")),
        ]
        .into_iter()
        .map(PortInfo::from_serialport)
        .collect();
        sort(&mut ports);
        let order: Vec<&str> = ports.iter().map(|p| p.port.as_str()).collect();
        assert_eq!(
            order,
            [
                "/dev/ttyUSB0",
                "/dev/ttyUSB1",
                "/dev/ttyACM0",
                "/dev/ttyUSB2"
            ]
        );
    }

    #[test]
    fn listing_this_machine_names_only_existing_devices() {
        // The machine running the tests may have no serial port at all; whatever is listed
        // must be a device node that exists.
        match list() {
            Ok(ports) => {
                for p in ports {
                    assert!(Path::new(&p.port).exists(), "{p:?}");
                }
            }
            Err(PortsError::NoSysfs(_)) => eprintln!("no sysfs here; listing not checked"),
            Err(e) => panic!("{e}"),
        }
    }
}
