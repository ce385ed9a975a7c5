//! Service configuration: `config/default.toml` (compiled in), then an optional file, then
//! environment variables, each layer overriding the one before.
//!
//! Flow: [`Config::load`] merges the layers as TOML tables ([`merge_tables`], [`apply_env`]) and
//! deserialises the result once, so a bad value anywhere is reported with the layer it came
//! from. `[motor]` is parsed here, once, into the driver's own [`MotorConfig`] (so a typo in it
//! fails at start-up and every user of the limits sees the same value); `[camera]` keeps its
//! driver table, which the camera module parses when the rig opens. [`Config::rig_settings`]
//! hands the instrument settings to `sweep::rig`, which knows nothing of this file.

use crate::instrument::motor::MotorConfig;
use crate::store::{DbOptions, DbUrl};
use crate::sweep::plan::SweepPlan;
use crate::sweep::rig::RigSettings;
pub use crate::sweep::rig::{CameraBackendKind, SimSurface as SimConfig};
use serde::de::Error as _;
use serde::{Deserialize, Deserializer, Serialize};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use thiserror::Error;

/// The documented defaults, also the reference for which keys exist.
pub const DEFAULT_TOML: &str = include_str!("../config/default.toml");

/// Prefix of environment overrides: `GONIO_LISTEN`, `GONIO_MOTOR__PORT`.
pub const ENV_PREFIX: &str = "GONIO_";

/// Why a configuration cannot be used.
#[derive(Debug, Error)]
pub enum ConfigError {
    #[error("cannot read config file {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("config file {path} is not valid TOML: {source}")]
    Parse {
        path: PathBuf,
        source: toml::de::Error,
    },
    #[error("configuration (after applying {origin}) is invalid: {source}")]
    Invalid {
        origin: String,
        source: toml::de::Error,
    },
    #[error("{key}: {message}")]
    Value { key: String, message: String },
}

/// The whole service configuration. Field docs live in `config/default.toml`.
#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub listen: SocketAddr,
    pub data_dir: PathBuf,
    /// `sqlite://<file>` (empty: the file in `data_dir`) or `postgres://…` ([`crate::store::DbUrl`]).
    pub database_url: String,
    /// `[database]`: pool limits, start-up retries and TLS of the PostgreSQL connection.
    pub database: DbOptions,
    pub api: ApiConfig,
    pub workers: WorkersConfig,
    pub motor: MotorSection,
    pub camera: CameraSection,
    pub optics: OpticsConfig,
    /// `[sweep]`: the default plan (degrees and seconds); a request overrides any key of it.
    pub sweep: SweepPlan,
    pub sim: SimConfig,
}

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ApiConfig {
    pub keys: Vec<String>,
    /// `None` ("auto" in the file): open only when `listen` is a loopback address
    /// ([`Config::read_only_open`]).
    #[serde(
        deserialize_with = "auto_or_bool::de",
        serialize_with = "auto_or_bool::ser"
    )]
    pub read_only_open: Option<bool>,
    pub auth_failures_per_minute: u32,
    pub cors_origins: Vec<String>,
    pub max_upload_mib: u64,
}

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct WorkersConfig {
    pub compute: usize,
    pub compute_threads: usize,
    pub compute_nice: i32,
    /// Scheduling class of the compute pool's threads (Linux): `SCHED_BATCH` at
    /// `compute_nice`, or `SCHED_IDLE`; see `service::compute::ComputePolicy`.
    pub compute_policy: crate::service::compute::ComputePolicy,
    /// Time slice the threads that answer HTTP ask of the scheduler, us (0: the kernel's
    /// default); see `service::compute::request_slice`.
    pub http_slice_us: u64,
    pub max_attempts: u32,
    pub retry_backoff_s: f64,
    /// How long a claimed compute job stays its worker's without a heartbeat, s.
    pub lease_s: f64,
    /// How often a worker renews its leases and reports itself, s.
    pub heartbeat_s: f64,
}

/// `[motor]`: the port, and the driver's own settings ([`MotorConfig`], unknown keys refused).
#[derive(Clone, Debug, Serialize)]
pub struct MotorSection {
    /// A serial device path, or `sim` for the PTY emulator.
    pub port: String,
    #[serde(flatten)]
    pub driver: MotorConfig,
}

impl<'de> Deserialize<'de> for MotorSection {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let mut t = toml::Table::deserialize(d)?;
        let port = match t.remove("port") {
            Some(toml::Value::String(p)) => p,
            Some(other) => {
                return Err(D::Error::custom(format!(
                    "motor.port must be a string, got {other}"
                )));
            }
            None => return Err(D::Error::missing_field("port")),
        };
        let driver = toml::Value::Table(t)
            .try_into()
            .map_err(|e: toml::de::Error| D::Error::custom(format!("[motor] {}", e.message())))?;
        Ok(MotorSection { port, driver })
    }
}

impl MotorSection {
    pub fn is_sim(&self) -> bool {
        self.port == "sim"
    }
}

/// `[camera]`: the backend, the duration-estimate overhead and the backend's own settings.
#[derive(Clone, Debug, Deserialize, Serialize)]
pub struct CameraSection {
    pub backend: CameraBackendKind,
    pub overhead_s: f64,
    #[serde(flatten)]
    pub driver: toml::Table,
}

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct OpticsConfig {
    pub wavelength_um: f64,
    pub setup: String,
}

impl Default for Config {
    fn default() -> Self {
        // The compiled-in file is covered by a unit test, so this cannot fail at run time.
        Config::from_table(default_table(), "built-in defaults")
            .expect("config/default.toml is valid")
    }
}

fn default_table() -> toml::Table {
    DEFAULT_TOML
        .parse()
        .expect("config/default.toml is valid TOML")
}

impl Config {
    /// Defaults, then `file` (if any), then `GONIO_*` variables from `env`.
    /// Returns the configuration and the environment keys that matched nothing (to warn about).
    pub fn load(
        file: Option<&Path>,
        env: impl IntoIterator<Item = (String, String)>,
    ) -> Result<(Config, Vec<String>), ConfigError> {
        let mut table = default_table();
        let mut origin = "built-in defaults".to_string();
        if let Some(path) = file {
            let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
                path: path.to_path_buf(),
                source,
            })?;
            let overlay: toml::Table = text.parse().map_err(|source| ConfigError::Parse {
                path: path.to_path_buf(),
                source,
            })?;
            merge_tables(&mut table, overlay);
            origin = format!("config file {}", path.display());
        }
        let (applied, ignored) = apply_env(&mut table, env);
        if !applied.is_empty() {
            origin = format!("{origin} and environment {}", applied.join(", "));
        }
        Ok((Config::from_table(table, &origin)?, ignored))
    }

    fn from_table(table: toml::Table, origin: &str) -> Result<Config, ConfigError> {
        let cfg: Config =
            toml::Value::Table(table)
                .try_into()
                .map_err(|source| ConfigError::Invalid {
                    origin: origin.to_string(),
                    source,
                })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks that cannot be expressed in types.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |key: &str, message: String| {
            Err(ConfigError::Value {
                key: key.into(),
                message,
            })
        };
        let url = match DbUrl::parse(&self.database_url) {
            Ok(u) => u,
            Err(e) => return bad("database_url", e.to_string()),
        };
        if self.workers.compute == 0 && !matches!(url, DbUrl::Postgres(_)) {
            return bad(
                "workers.compute",
                "must be at least 1 with a SQLite database (0 leaves predictions to `gonio worker` processes, which need database_url = \"postgres://…\")".into(),
            );
        }
        if !(self.workers.heartbeat_s.is_finite() && self.workers.heartbeat_s > 0.0) {
            return bad(
                "workers.heartbeat_s",
                format!(
                    "{} is not a positive number of seconds",
                    self.workers.heartbeat_s
                ),
            );
        }
        if !(self.workers.lease_s.is_finite()
            && self.workers.lease_s >= 2.0 * self.workers.heartbeat_s)
        {
            return bad(
                "workers.lease_s",
                format!(
                    "{} s must be at least two heartbeats ({} s), so one late heartbeat does not lose the job",
                    self.workers.lease_s,
                    2.0 * self.workers.heartbeat_s
                ),
            );
        }
        if self.database.max_connections == 0 {
            return bad("database.max_connections", "must be at least 1".into());
        }
        if self.database.connect_attempts == 0 {
            return bad("database.connect_attempts", "must be at least 1".into());
        }
        if !(self.database.acquire_timeout_s.is_finite() && self.database.acquire_timeout_s > 0.0) {
            return bad(
                "database.acquire_timeout_s",
                "must be a positive number of seconds".into(),
            );
        }
        if !(self.database.connect_backoff_s.is_finite() && self.database.connect_backoff_s >= 0.0)
        {
            return bad(
                "database.connect_backoff_s",
                "must be zero or a positive number of seconds".into(),
            );
        }
        if !(0..=19).contains(&self.workers.compute_nice) {
            return bad(
                "workers.compute_nice",
                format!("{} is not a niceness in 0..=19", self.workers.compute_nice),
            );
        }
        if self.workers.http_slice_us != 0
            && !crate::service::compute::SLICE_US_RANGE.contains(&self.workers.http_slice_us)
        {
            return bad(
                "workers.http_slice_us",
                format!(
                    "{} us is outside the scheduler's 100..=100000 us (or 0 for its default)",
                    self.workers.http_slice_us
                ),
            );
        }
        if self.workers.max_attempts == 0 {
            return bad("workers.max_attempts", "must be at least 1".into());
        }
        if !(self.workers.retry_backoff_s.is_finite() && self.workers.retry_backoff_s >= 0.0) {
            return bad(
                "workers.retry_backoff_s",
                "must be a non-negative number of seconds".into(),
            );
        }
        if !(self.optics.wavelength_um.is_finite() && self.optics.wavelength_um > 0.0) {
            return bad(
                "optics.wavelength_um",
                format!("{} is not a positive wavelength", self.optics.wavelength_um),
            );
        }
        for (i, k) in self.api.keys.iter().enumerate() {
            if let Err(message) = crate::api::auth::check_key_entry(k) {
                return bad(&format!("api.keys[{i}]"), message);
            }
        }
        if self.api.keys.iter().any(|k| k.len() < 8) {
            return bad(
                "api.keys",
                "every key must have at least 8 characters".into(),
            );
        }
        if self.motor.port.is_empty() {
            return bad("motor.port", "give a serial device path or \"sim\"".into());
        }
        if let Err(e) = self.motor.driver.validate() {
            return bad("motor", e.to_string());
        }
        if !(self.sim.sigma_um > 0.0 && self.sim.correlation_um > 0.0 && self.sim.time_scale > 0.0)
        {
            return bad(
                "sim",
                "sigma_um, correlation_um and time_scale must be positive".into(),
            );
        }
        Ok(())
    }
}

/// `"auto"` or a boolean, for `api.read_only_open`.
mod auto_or_bool {
    use serde::de::Error as _;
    use serde::{Deserialize, Deserializer, Serializer};

    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Raw {
        Flag(bool),
        Word(String),
    }

    pub fn de<'de, D: Deserializer<'de>>(d: D) -> Result<Option<bool>, D::Error> {
        match Raw::deserialize(d)? {
            Raw::Flag(b) => Ok(Some(b)),
            Raw::Word(w) if w == "auto" => Ok(None),
            Raw::Word(w) => Err(D::Error::custom(format!(
                "expected true, false or \"auto\", got {w:?}"
            ))),
        }
    }

    pub fn ser<S: Serializer>(v: &Option<bool>, s: S) -> Result<S::Ok, S::Error> {
        match v {
            Some(b) => s.serialize_bool(*b),
            None => s.serialize_str("auto"),
        }
    }
}

impl Config {
    /// Whether GET requests (and `/metrics`) are answered without a key: `api.read_only_open`
    /// when set, else only when listening on a loopback address (so a LAN-facing service never
    /// opens its reads by default).
    pub fn read_only_open(&self) -> bool {
        self.api
            .read_only_open
            .unwrap_or_else(|| self.listen.ip().is_loopback())
    }

    /// The instrument settings `sweep::rig::open` needs.
    pub fn rig_settings(&self) -> RigSettings {
        RigSettings {
            motor_port: self.motor.port.clone(),
            motor: self.motor.driver.clone(),
            camera_backend: self.camera.backend,
            camera: self.camera.driver.clone(),
            camera_overhead_s: self.camera.overhead_s,
            sim: self.sim.clone(),
            theta_v_deg: self.sweep.theta_v_deg,
            wavelength_um: self.optics.wavelength_um,
        }
    }
}

/// Recursively overlays `overlay` on `base`: tables merge key by key, anything else replaces.
pub fn merge_tables(base: &mut toml::Table, overlay: toml::Table) {
    for (key, value) in overlay {
        match (base.get_mut(&key), value) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge_tables(b, o),
            (_, v) => {
                base.insert(key, v);
            }
        }
    }
}

/// Applies `GONIO_KEY` / `GONIO_SECTION__KEY` overrides for keys that exist in `table`.
/// Returns (applied variable names, ignored variable names). `GONIO_LOG` is the log filter,
/// not a config key, and is skipped silently.
pub fn apply_env(
    table: &mut toml::Table,
    env: impl IntoIterator<Item = (String, String)>,
) -> (Vec<String>, Vec<String>) {
    let mut applied = Vec::new();
    let mut ignored = Vec::new();
    let mut vars: Vec<(String, String)> = env
        .into_iter()
        .filter(|(k, _)| k.starts_with(ENV_PREFIX) && k != "GONIO_LOG")
        .collect();
    vars.sort();
    for (name, raw) in vars {
        let path: Vec<String> = name[ENV_PREFIX.len()..]
            .split("__")
            .map(|s| s.to_ascii_lowercase())
            .collect();
        let (last, sections) = path.split_last().expect("split yields at least one part");
        let Some(t) = section_mut(table, sections).filter(|t| t.contains_key(last)) else {
            ignored.push(name);
            continue;
        };
        t.insert(last.clone(), parse_env_value(&raw));
        applied.push(name);
    }
    (applied, ignored)
}

fn section_mut<'a>(table: &'a mut toml::Table, path: &[String]) -> Option<&'a mut toml::Table> {
    let mut t = table;
    for s in path {
        t = t.get_mut(s)?.as_table_mut()?;
    }
    Some(t)
}

/// A TOML value if the text parses as one (`8`, `true`, `["a"]`), else the text as a string, so
/// that `GONIO_MOTOR__PORT=/dev/ttyUSB0` needs no quoting.
fn parse_env_value(raw: &str) -> toml::Value {
    let doc = format!("v = {raw}");
    match doc.parse::<toml::Table>() {
        Ok(mut t) => t
            .remove("v")
            .unwrap_or_else(|| toml::Value::String(raw.to_string())),
        Err(_) => toml::Value::String(raw.to_string()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env(pairs: &[(&str, &str)]) -> Vec<(String, String)> {
        pairs
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect()
    }

    #[test]
    fn defaults_parse_and_run_on_simulated_hardware() {
        let cfg = Config::default();
        assert!(cfg.motor.is_sim());
        assert_eq!(cfg.camera.backend, CameraBackendKind::Sim);
        assert_eq!(cfg.sweep.theta_v_deg, 24.6);
        assert_eq!(cfg.motor.driver.counts_per_degree, 1638.4);
        assert!(cfg.sweep.validate().is_ok());
    }

    /// The driver's defaults are the documented ones, except the lab's narrower travel
    /// (±95° against the driver's generic ±180°): speeds, homing and timeouts agree, so no user
    /// of the limits sees another default.
    #[test]
    fn motor_defaults_are_the_documented_ones() {
        assert_eq!(
            Config::default().motor.driver,
            MotorConfig {
                soft_limits_deg: (-95.0, 95.0),
                ..MotorConfig::default()
            }
        );
        let (cfg, _) = Config::load(None, env(&[("GONIO_MOTOR__VELOCITY_DEG_S", "4")])).unwrap();
        assert_eq!(cfg.motor.driver.limits().velocity_deg_s, 4.0);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("lab.toml");
        std::fs::write(&path, "[motor]\nsoft_limit_deg = [-10, 10]\n").unwrap();
        let err = Config::load(Some(&path), Vec::new())
            .unwrap_err()
            .to_string();
        assert!(err.contains("soft_limit_deg"), "a typo is refused: {err}");
        std::fs::write(&path, "[motor]\nsoft_limits_deg = [10, -10]\n").unwrap();
        let err = Config::load(Some(&path), Vec::new())
            .unwrap_err()
            .to_string();
        assert!(err.contains("soft_limits_deg"), "{err}");
    }

    /// The compute pool's scheduling class: batch by default, "idle" from the environment,
    /// anything else refused with the key and the variants it could have been.
    #[test]
    fn the_compute_policy_is_batch_by_default_and_idle_on_request() {
        use crate::service::compute::ComputePolicy;
        assert_eq!(
            Config::default().workers.compute_policy,
            ComputePolicy::Batch
        );
        let (cfg, _) =
            Config::load(None, env(&[("GONIO_WORKERS__COMPUTE_POLICY", "idle")])).unwrap();
        assert_eq!(cfg.workers.compute_policy, ComputePolicy::Idle);
        let err = Config::load(None, env(&[("GONIO_WORKERS__COMPUTE_POLICY", "realtime")]))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("compute_policy") && err.contains("realtime") && err.contains("idle"),
            "{err}"
        );
    }

    /// Every `[database]` key has a default, so each can be set from the environment; the
    /// CA file's empty default means none.
    #[test]
    fn every_database_key_is_settable_from_the_environment() {
        let cfg = Config::default();
        assert_eq!(cfg.database, crate::store::DbOptions::default());
        assert_eq!(cfg.database.ssl_root_cert, None);
        let (cfg, ignored) = Config::load(
            None,
            env(&[
                ("GONIO_DATABASE__SSL_MODE", "verify-full"),
                ("GONIO_DATABASE__SSL_ROOT_CERT", "/etc/gonio/db-ca.pem"),
                ("GONIO_DATABASE__MAX_CONNECTIONS", "3"),
                ("GONIO_DATABASE__MIN_CONNECTIONS", "1"),
                ("GONIO_DATABASE__ACQUIRE_TIMEOUT_S", "2.5"),
                ("GONIO_DATABASE__CONNECT_ATTEMPTS", "7"),
                ("GONIO_DATABASE__CONNECT_BACKOFF_S", "0.5"),
            ]),
        )
        .unwrap();
        assert!(ignored.is_empty(), "{ignored:?}");
        assert_eq!(
            cfg.database,
            crate::store::DbOptions {
                max_connections: 3,
                min_connections: 1,
                acquire_timeout_s: 2.5,
                connect_attempts: 7,
                connect_backoff_s: 0.5,
                ssl_mode: crate::store::SslMode::VerifyFull,
                ssl_root_cert: Some("/etc/gonio/db-ca.pem".into()),
            }
        );
    }

    #[test]
    fn env_overrides_top_level_and_section_keys_with_typed_values() {
        let (cfg, ignored) = Config::load(
            None,
            env(&[
                ("GONIO_LISTEN", "0.0.0.0:9000"),
                ("GONIO_MOTOR__PORT", "/dev/ttyUSB0"),
                ("GONIO_WORKERS__COMPUTE", "4"),
                ("GONIO_API__KEYS", r#"["0123456789"]"#),
                ("GONIO_API__READ_ONLY_OPEN", "false"),
                ("GONIO_LOG", "debug"),
                ("GONIO_NO_SUCH", "1"),
                ("PATH", "/bin"),
            ]),
        )
        .unwrap();
        assert_eq!(cfg.listen.to_string(), "0.0.0.0:9000");
        assert_eq!(cfg.motor.port, "/dev/ttyUSB0");
        assert_eq!(cfg.workers.compute, 4);
        assert_eq!(cfg.api.keys, vec!["0123456789".to_string()]);
        assert_eq!(cfg.api.read_only_open, Some(false));
        assert!(!cfg.read_only_open());
        // "auto": open on loopback only.
        let (mut cfg, _) = Config::load(None, Vec::new()).unwrap();
        assert_eq!(cfg.api.read_only_open, None);
        assert!(cfg.read_only_open(), "default listen is loopback");
        cfg.listen = "0.0.0.0:8620".parse().unwrap();
        assert!(!cfg.read_only_open());
        cfg.listen = "[::1]:8620".parse().unwrap();
        assert!(cfg.read_only_open());
        let err = Config::load(None, env(&[("GONIO_API__READ_ONLY_OPEN", "maybe")]))
            .unwrap_err()
            .to_string();
        assert!(err.contains("read_only_open"), "{err}");
        assert_eq!(ignored, vec!["GONIO_NO_SUCH".to_string()]);
    }

    #[test]
    fn file_overlays_defaults_and_bad_values_name_their_origin() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("lab.toml");
        std::fs::write(&path, "[sweep]\nsettle_s = 2.0\n").unwrap();
        let (cfg, _) = Config::load(Some(&path), Vec::new()).unwrap();
        assert_eq!(cfg.sweep.settle_s, 2.0);
        assert_eq!(
            cfg.sweep.fine_step_deg, 0.5,
            "untouched keys keep their defaults"
        );

        std::fs::write(&path, "[workers]\ncompute = \"many\"\n").unwrap();
        let err = Config::load(Some(&path), Vec::new())
            .unwrap_err()
            .to_string();
        assert!(err.contains("lab.toml") && err.contains("compute"), "{err}");

        let err = Config::load(None, env(&[("GONIO_WORKERS__COMPUTE", "0")]))
            .unwrap_err()
            .to_string();
        assert!(err.contains("workers.compute"), "{err}");
    }
}
