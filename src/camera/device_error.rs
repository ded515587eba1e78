//! The error of opening or driving a V4L2 device, capture or output side:
//! every variant names the device, so a log line says which camera failed.

use std::io;
use std::path::PathBuf;

/// Why a V4L2 device could not be opened, configured or used.
#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    #[error("{device}: cannot open: {source}")]
    Open {
        device: PathBuf,
        #[source]
        source: io::Error,
    },
    #[error("{device}: {message}")]
    Unsupported { device: PathBuf, message: String },
    #[error("{device}: {what}: {source}")]
    Io {
        device: PathBuf,
        what: &'static str,
        #[source]
        source: io::Error,
    },
}
