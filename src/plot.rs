//! What the SVG plots share: the font. plotters lays text out with
//! ab_glyph, which needs a TrueType font registered once per process.

use std::path::Path;

/// Where the font is looked for when `RECOATER_FONT` is not set.
pub const FONT_PATHS: [&str; 2] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
];

/// Why no font could be registered.
#[derive(Debug, thiserror::Error)]
pub enum FontError {
    /// Neither `RECOATER_FONT` nor any of [`FONT_PATHS`] exists.
    #[error("no font for the plot: install fonts-dejavu-core or set RECOATER_FONT")]
    Missing,
    /// The font file cannot be read.
    #[error("{path}: {source}")]
    Read {
        /// The font file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// The file is not a font plotters can use.
    #[error("{0}: not a usable font")]
    Unusable(String),
}

/// Registers `RECOATER_FONT`, or the first of [`FONT_PATHS`] that exists,
/// as plotters' `sans-serif` and returns its path.
///
/// # Errors
/// A [`FontError`] when no font is found or the file is not a usable font.
pub fn register_font() -> Result<String, FontError> {
    let font_path = std::env::var("RECOATER_FONT")
        .ok()
        .into_iter()
        .chain(FONT_PATHS.iter().map(|s| s.to_string()))
        .find(|p| Path::new(p).exists())
        .ok_or(FontError::Missing)?;
    let bytes = std::fs::read(&font_path).map_err(|source| FontError::Read {
        path: font_path.clone(),
        source,
    })?;
    plotters::style::register_font(
        "sans-serif",
        plotters::style::FontStyle::Normal,
        // plotters keeps the font for the rest of the process.
        Box::leak(bytes.into_boxed_slice()),
    )
    .map_err(|_| FontError::Unusable(font_path.clone()))?;
    Ok(font_path)
}
