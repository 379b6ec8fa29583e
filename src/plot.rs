//! What the SVG plots share: the font. plotters lays text out with
//! ab_glyph, which needs a TrueType font registered once per process.

use std::path::Path;

/// Where the font is looked for when `RECOATER_FONT` is not set.
pub const FONT_PATHS: [&str; 2] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
];

/// Registers `RECOATER_FONT`, or the first of [`FONT_PATHS`] that exists,
/// as plotters' `sans-serif` and returns its path.
///
/// # Errors
/// A message when no font is found or the file is not a usable font.
pub fn register_font() -> Result<String, String> {
    let font_path = std::env::var("RECOATER_FONT")
        .ok()
        .into_iter()
        .chain(FONT_PATHS.iter().map(|s| s.to_string()))
        .find(|p| Path::new(p).exists())
        .ok_or("no font for the plot: install fonts-dejavu-core or set RECOATER_FONT")?;
    let bytes = std::fs::read(&font_path).map_err(|e| format!("{font_path}: {e}"))?;
    plotters::style::register_font(
        "sans-serif",
        plotters::style::FontStyle::Normal,
        // plotters keeps the font for the rest of the process.
        Box::leak(bytes.into_boxed_slice()),
    )
    .map_err(|_| format!("{font_path}: not a usable font"))?;
    Ok(font_path)
}
