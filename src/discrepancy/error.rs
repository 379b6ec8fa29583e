//! The workflow's error: a bad dataset (the caller's to fix) or a failure
//! of the workflow itself. Callers choose what each means to them — an
//! exit code, an HTTP status — from [`Error::is_bad_input`].

use std::path::{Path, PathBuf};

use crate::positioner::files::FileError;

/// Why the workflow stopped without a report.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A dataset or run file is malformed; the message names the file, the
    /// line and the column.
    #[error(transparent)]
    BadFile(#[from] FileError),
    /// An inline dataset is malformed; the message says which field.
    #[error("{0}")]
    BadInput(String),
    /// The training runs do not determine the base model.
    #[error("the base model cannot be fitted: the training runs do not determine it")]
    Unfittable,
    /// Reading or writing a file failed.
    #[error("{}{source}", prefix(.path.as_deref()))]
    Io {
        /// The file as the message names it (some messages name none).
        path: Option<PathBuf>,
        /// What failed.
        source: std::io::Error,
    },
    /// JSON could not be written or read back.
    #[error(transparent)]
    Json(#[from] serde_json::Error),
    /// No font was found for the plot.
    #[error("{0}")]
    Font(String),
    /// The plot could not be drawn.
    #[error("{}: {message}", .path.display())]
    Plot {
        /// The SVG file.
        path: PathBuf,
        /// What the plotting library said.
        message: String,
    },
}

impl Error {
    /// Whether the dataset is at fault rather than the workflow: a
    /// malformed file or inline dataset.
    pub fn is_bad_input(&self) -> bool {
        matches!(self, Error::BadFile(_) | Error::BadInput(_))
    }

    /// An I/O failure on `path`, named in the message.
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        Error::Io {
            path: Some(path.to_path_buf()),
            source,
        }
    }

    /// An I/O failure whose message is the system's alone.
    pub(crate) fn io_bare(source: std::io::Error) -> Self {
        Error::Io { path: None, source }
    }
}

fn prefix(path: Option<&Path>) -> String {
    path.map_or_else(String::new, |p| format!("{}: ", p.display()))
}
