//! Service configuration: `config/default.toml`, overridable by environment variables.
