//! Where panoloc keeps what it downloads: `$PANOLOC_HOME`, default `~/.cache/panoloc`.

use std::path::PathBuf;

/// The root of panoloc's cache: `$PANOLOC_HOME`, else `$HOME/.cache/panoloc`.
pub fn home_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("PANOLOC_HOME").filter(|d| !d.is_empty()) {
        return PathBuf::from(dir);
    }
    let home = std::env::var_os("HOME").map(PathBuf::from).unwrap_or_else(|| PathBuf::from("."));
    home.join(".cache").join("panoloc")
}

/// Converted model weights (`*.safetensors`) live here.
pub fn models_dir() -> PathBuf {
    home_dir().join("models")
}

/// Unpacked demo and test data (the geovisio panoramas) live here.
pub fn data_dir() -> PathBuf {
    home_dir().join("data")
}
