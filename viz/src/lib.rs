//! Plots and episode renders for PMP-DRL.
//!
//! - [`chart`]: line charts ([`line_chart`]) and grouped bar charts with confidence-interval
//!   whiskers ([`bar_chart`]), written as PNG or SVG by the output's extension, and
//!   [`png_and_svg`] to write both for one stem path.
//! - [`render`]: a bird's-eye view of one step of an episode ([`FrameView`]): the road's
//!   lanes, the ego, the neighbouring vehicles with their predicted futures faded by the
//!   grid's occupancy probability, the 13×3 context grid around the ego (present channel and
//!   the maximum over the future channels) and a caption with the time, the action and the
//!   speed; [`render_png`] writes one frame, [`render_gif`] an animation.
//! - [`episode`]: [`FrameView`]s from a running [`pmp_common::env::Env`]
//!   ([`FrameView::capture`]) and a whole episode played by a policy ([`record_episode`]).
//!
//! Text is drawn with the embedded DejaVu Sans (`assets/DejaVuSans.ttf`, licence in
//! `assets/DejaVuSans-LICENSE`), so no system fonts are needed at run time; SVG files name the
//! generic `sans-serif` family and leave the font to the viewer.
//!
//! Axes follow the data (see the repository's "Units and frames"): `x` lateral from the left
//! road edge growing to the right, `y` along the direction of travel, metres. Renders draw the
//! direction of travel left to right, so the road's left edge (lane 1) is at the top.

pub mod chart;
pub mod episode;
mod error;
mod raster;
pub mod render;
#[cfg(test)]
mod tests;

pub use chart::{BarGroup, Series, bar_chart, line_chart, png_and_svg};
pub use episode::{RecordOptions, Recording, episode_steps, record_episode};
pub use error::{Error, Result};
pub use raster::{read_gif_frames, read_png};
pub use render::{
    FrameView, GridView, PredictedPose, RenderOptions, RoadView, VehicleView, render_gif,
    render_gif_with, render_png, render_png_with, render_rgb,
};

use std::sync::OnceLock;

/// DejaVu Sans, embedded.
static DEJAVU_SANS: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");

/// Font family names plotters may ask for; all are served by the embedded font.
const FAMILIES: [&str; 3] = ["sans-serif", "serif", "monospace"];

/// Registers the embedded font with plotters (once per process). Every drawing function
/// calls it first.
pub(crate) fn ensure_fonts() -> Result<()> {
    static OK: OnceLock<bool> = OnceLock::new();
    let ok = *OK.get_or_init(|| {
        use plotters::style::FontStyle;
        let styles = [FontStyle::Normal, FontStyle::Bold, FontStyle::Italic, FontStyle::Oblique];
        FAMILIES.iter().all(|family| {
            styles
                .iter()
                .all(|&style| plotters::style::register_font(family, style, DEJAVU_SANS).is_ok())
        })
    });
    if ok {
        Ok(())
    } else {
        Err(Error::Font("the embedded DejaVu Sans could not be parsed".into()))
    }
}
