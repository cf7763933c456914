//! Bird's-eye renders of episode steps, like the paper's scenario figures.
//!
//! One [`FrameView`] holds what a step shows: the road, the ego, its neighbours with their
//! predicted futures, the context grid and a caption. The picture, top to bottom:
//!
//! - a caption: title, time and frame; the action chosen and the ego's speed, and any event
//!   of the step (near collision, off road) in red;
//! - the road around the ego (±[`RenderOptions::half_window_m`] along the road, the direction
//!   of travel to the right, lane 1 at the top), drawn to scale: lanes with dashed markings,
//!   the neighbours as boxes of their recorded length and width (NGSIM positions are the
//!   front centre), their predicted positions at 1, 2 and 3 s as faded boxes whose opacity is
//!   the grid's occupancy probability `P(τ)` and the predicted path as a thin line, the ego
//!   (orange) with its constant-velocity projection, the logged position of the recorded
//!   driver as a dashed outline, and the 13×3 grid around the ego with the cells occupied at
//!   present shaded;
//! - distances from the ego along the road;
//! - two panels with the grid's values in the road's orientation (ahead to the right): the
//!   present channel and the maximum over the 30 predicted channels;
//! - a legend.

use std::path::Path;

use plotters::coord::Shift;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use pmp_common::action::Action;
use pmp_common::grid::CHANNELS;
use pmp_common::grid::{COLS, ContextGrid, EGO_COL, EGO_ROW, GridGeometry, GridMode, PAST, ROWS};
use pmp_common::units::LANE_WIDTH_M;

use crate::raster::{self, Format};
use crate::{Error, Result};

/// Vehicle length used when the data has none, metres.
pub const DEFAULT_LENGTH_M: f64 = 4.5;
/// Vehicle width used when the data has none, metres.
pub const DEFAULT_WIDTH_M: f64 = 1.8;

/// A predicted (or projected) position of a vehicle `tau` steps ahead.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PredictedPose {
    /// Steps ahead (1..=30, 0.1 s each).
    pub tau: usize,
    /// Lateral position, metres.
    pub x: f64,
    /// Longitudinal position, metres.
    pub y: f64,
    /// Heading from the `y` axis, radians (positive to the right).
    pub yaw: f64,
    /// Occupancy probability the grid gives this prediction, `P(τ)`: the box's opacity.
    pub p: f32,
}

/// A vehicle in a frame.
#[derive(Debug, Clone, PartialEq)]
pub struct VehicleView {
    /// NGSIM `Vehicle_ID`.
    pub id: u32,
    /// Lateral position of the front centre, metres.
    pub x: f64,
    /// Longitudinal position of the front centre, metres.
    pub y: f64,
    /// Heading from the `y` axis, radians (positive to the right).
    pub yaw: f64,
    /// Length, metres.
    pub length: f64,
    /// Width, metres.
    pub width: f64,
    /// Predicted future positions (neighbours: the prediction cache; ego: its
    /// constant-velocity projection, which the future channels are relative to).
    pub future: Vec<PredictedPose>,
}

impl VehicleView {
    /// A vehicle without predictions; non-positive or non-finite sizes become
    /// [`DEFAULT_LENGTH_M`] × [`DEFAULT_WIDTH_M`].
    pub fn new(id: u32, x: f64, y: f64, yaw: f64, length: f64, width: f64) -> VehicleView {
        let ok = |v: f64, d: f64| if v.is_finite() && v > 0.1 { v } else { d };
        VehicleView {
            id,
            x,
            y,
            yaw: if yaw.is_finite() { yaw } else { 0.0 },
            length: ok(length, DEFAULT_LENGTH_M),
            width: ok(width, DEFAULT_WIDTH_M),
            future: Vec::new(),
        }
    }
}

/// The road: `lanes` lanes of `lane_width` metres from the left edge `x = 0`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RoadView {
    /// Number of lanes.
    pub lanes: u32,
    /// Lane width, metres.
    pub lane_width: f64,
}

impl RoadView {
    /// A road `width` metres wide in lanes of 12 ft (as the environment's off-road test).
    pub fn from_width(width: f64) -> RoadView {
        let lanes = if width.is_finite() && width > 0.0 {
            (width / LANE_WIDTH_M).round().clamp(1.0, 32.0) as u32
        } else {
            6
        };
        RoadView { lanes, lane_width: LANE_WIDTH_M }
    }

    /// Road width, metres.
    pub fn width(&self) -> f64 {
        f64::from(self.lanes) * self.lane_width
    }
}

/// The two views of a context grid the render shows, `[row][col]` (row 0 the furthest ahead,
/// col 0 the left lane), with the grid's geometry for the overlay.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridView {
    /// The present channel (`t`, channel 29): 1 where a vehicle is.
    pub present: [[f32; COLS]; ROWS],
    /// Maximum over the predicted channels (`t + 1 ..= t + 30`); zero outside PMP mode.
    pub future_max: [[f32; COLS]; ROWS],
    /// The grid's mode.
    pub mode: GridMode,
    /// Cell sizes.
    pub geometry: GridGeometry,
}

impl GridView {
    /// The views of `grid`, built in `mode` with `geometry`.
    pub fn from_grid(grid: &ContextGrid, mode: GridMode, geometry: GridGeometry) -> GridView {
        let mut present = [[0f32; COLS]; ROWS];
        let mut future_max = [[0f32; COLS]; ROWS];
        for r in 0..ROWS {
            for c in 0..COLS {
                present[r][c] = grid.get(PAST - 1, r, c);
                future_max[r][c] =
                    (PAST..CHANNELS).map(|ch| grid.get(ch, r, c)).fold(0.0, f32::max);
            }
        }
        GridView { present, future_max, mode, geometry }
    }
}

/// Everything one rendered step shows.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameView {
    /// First caption line, e.g. `vehicle 1234 · rule-based · us-101:0750-0805`.
    pub title: String,
    /// NGSIM frame of the step.
    pub frame: u32,
    /// Time since the episode's start, seconds.
    pub time_s: f64,
    /// The ego.
    pub ego: VehicleView,
    /// The ego's speed, m/s.
    pub speed: f64,
    /// Where the recorded driver was at this frame (its logged position and heading).
    pub logged: Option<VehicleView>,
    /// The other vehicles near the ego, with their predictions.
    pub neighbours: Vec<VehicleView>,
    /// The ego's context grid, if any.
    pub grid: Option<GridView>,
    /// The action chosen at this step.
    pub action: Option<Action>,
    /// The road.
    pub road: RoadView,
    /// Events of the step shown in the caption, e.g. `near collision`.
    pub events: Vec<String>,
}

/// How frames are drawn.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderOptions {
    /// Image width, pixels (the height follows from the road). Default 1000.
    pub width: u32,
    /// Half of the road length shown, metres ahead of and behind the ego. Default 60.
    pub half_window_m: f64,
    /// Predicted boxes are drawn every this many steps ahead (10: at 1, 2 and 3 s). Default 10.
    pub predicted_every: usize,
}

impl Default for RenderOptions {
    fn default() -> Self {
        RenderOptions { width: 1000, half_window_m: 60.0, predicted_every: 10 }
    }
}

impl RenderOptions {
    fn validate(&self) -> Result<()> {
        if !(self.half_window_m.is_finite() && self.half_window_m >= 5.0) {
            return Err(Error::invalid(
                "half window",
                format!("{} m (at least 5 m)", self.half_window_m),
            ));
        }
        if !(400..=8000).contains(&self.width) {
            return Err(Error::invalid("width", format!("{} px (400 to 8000)", self.width)));
        }
        if self.predicted_every == 0 {
            return Err(Error::invalid("predicted_every", "must be at least 1"));
        }
        Ok(())
    }
}

/// Writes one frame as a PNG (default options).
pub fn render_png(frame: &FrameView, out: &Path) -> Result<()> {
    render_png_with(frame, &RenderOptions::default(), out)
}

/// Writes one frame as a PNG.
pub fn render_png_with(frame: &FrameView, opts: &RenderOptions, out: &Path) -> Result<()> {
    if raster::format_of(out) != Some(Format::Png) {
        return Err(Error::Format { path: out.to_path_buf(), expected: ".png" });
    }
    let (w, h, rgb) = render_rgb(frame, opts)?;
    raster::write_png(out, w, h, &rgb)
}

/// Writes frames as an animated GIF at `fps` frames per second (default options). All frames
/// should have the same road (as the frames of one episode do).
pub fn render_gif(frames: &[FrameView], out: &Path, fps: f64) -> Result<()> {
    render_gif_with(frames, &RenderOptions::default(), out, fps)
}

/// Writes frames as an animated GIF at `fps` frames per second (0.5 to 50).
pub fn render_gif_with(
    frames: &[FrameView],
    opts: &RenderOptions,
    out: &Path,
    fps: f64,
) -> Result<()> {
    if raster::format_of(out) != Some(Format::Gif) {
        return Err(Error::Format { path: out.to_path_buf(), expected: ".gif" });
    }
    if !(fps.is_finite() && (0.5..=50.0).contains(&fps)) {
        return Err(Error::invalid("fps", format!("{fps} (0.5 to 50)")));
    }
    if frames.is_empty() {
        return Err(Error::invalid("frames", "no frame to render"));
    }
    opts.validate()?;
    // Every frame at one size: the first frame's road, and a lateral extent that shows every
    // frame's ego (up to a limit).
    let road = frames[0].road;
    let extent = lateral_extent(&road, frames.iter());
    let mut bufs = Vec::with_capacity(frames.len());
    let (mut w, mut h) = (0, 0);
    for f in frames {
        let f = if f.road == road { f.clone() } else { FrameView { road, ..f.clone() } };
        let (fw, fh, rgb) = render_in(&f, opts, extent)?;
        (w, h) = (fw, fh);
        bufs.push(rgb);
    }
    let delay = (100.0 / fps).round().clamp(2.0, 200.0) as u16;
    raster::write_gif(out, w, h, &bufs, delay)
}

// ---------------------------------------------------------------------------------------------
// Layout
// ---------------------------------------------------------------------------------------------

const CAPTION_H: i32 = 62;
const LEFT: i32 = 58;
const RIGHT: i32 = 16;
const TICKS_H: i32 = 26;
const PANEL_TITLE_H: i32 = 22;
const CELL_H: i32 = 24;
const LEGEND_H: i32 = 40;

const BG: RGBColor = RGBColor(250, 250, 250);
const SHOULDER: RGBColor = RGBColor(196, 208, 186);
const ROAD: RGBColor = RGBColor(112, 112, 112);
const MARKING: RGBColor = RGBColor(245, 245, 245);
const EDGE_LEFT: RGBColor = RGBColor(250, 214, 60);
const CAR: RGBColor = RGBColor(58, 120, 216);
const CAR_EDGE: RGBColor = RGBColor(16, 48, 112);
const EGO: RGBColor = RGBColor(238, 108, 32);
const EGO_EDGE: RGBColor = RGBColor(30, 30, 30);
const GRID_LINE: RGBColor = RGBColor(255, 226, 40);
const TEXT: RGBColor = RGBColor(30, 30, 30);
const MUTED: RGBColor = RGBColor(96, 96, 96);
const ALERT: RGBColor = RGBColor(200, 30, 30);
const FUTURE_HOT: RGBColor = RGBColor(226, 110, 20);

/// Pixel geometry of one render.
pub(crate) struct Layout {
    w: i32,
    h: i32,
    /// Road panel: left, top, width, height.
    road: (i32, i32, i32, i32),
    /// Pixels per metre (both axes).
    ppm: f64,
    /// Lateral extent shown, metres.
    x_min: f64,
    x_max: f64,
    ticks_top: i32,
    panels_top: i32,
    cell_w: i32,
    legend_top: i32,
}

/// Lanes shown beyond each road edge at most, so that an ego far off the road does not make
/// the image huge (it is then marked at the panel's edge).
const MAX_OFF_ROAD_LANES: f64 = 4.0;

/// The lateral extent `(x_min, x_max)` a render shows: the road with one lane of shoulder on
/// each side, widened to show the egos of `frames`, at most [`MAX_OFF_ROAD_LANES`] lanes beyond
/// the edges.
fn lateral_extent<'a>(road: &RoadView, frames: impl Iterator<Item = &'a FrameView>) -> (f64, f64) {
    let lw = road.lane_width;
    let (mut lo, mut hi) = (-lw, road.width() + lw);
    for f in frames {
        // The box's lateral reach from its front centre, and half a metre.
        let r = f.ego.width / 2.0 + f.ego.length * f.ego.yaw.sin().abs() + 0.5;
        if f.ego.x.is_finite() {
            lo = lo.min(f.ego.x - r);
            hi = hi.max(f.ego.x + r);
        }
    }
    let lo = (lo / lw).floor() * lw;
    let hi = (hi / lw).ceil() * lw;
    (lo.max(-MAX_OFF_ROAD_LANES * lw), hi.min(road.width() + MAX_OFF_ROAD_LANES * lw))
}

fn layout(extent: (f64, f64), opts: &RenderOptions) -> Layout {
    let w = opts.width as i32;
    let road_w = w - LEFT - RIGHT;
    let ppm = f64::from(road_w) / (2.0 * opts.half_window_m);
    let (x_min, x_max) = extent;
    let road_h = ((x_max - x_min) * ppm).round().max(40.0) as i32;
    let road_top = CAPTION_H;
    let ticks_top = road_top + road_h;
    let panels_top = ticks_top + TICKS_H + 6;
    // Two panels of 13 cells side by side, 40 px apart.
    let cell_w = ((w - LEFT - RIGHT - 40) / 2 / ROWS as i32).clamp(16, 60);
    let legend_top = panels_top + PANEL_TITLE_H + CELL_H * COLS as i32 + 10;
    let h = legend_top + LEGEND_H;
    Layout {
        w,
        h,
        road: (LEFT, road_top, road_w, road_h),
        ppm,
        x_min,
        x_max,
        ticks_top,
        panels_top,
        cell_w,
        legend_top,
    }
}

/// The layout of a render of `frame`, for the tests.
#[cfg(test)]
pub(crate) fn test_layout(frame: &FrameView, opts: &RenderOptions) -> Layout {
    layout(lateral_extent(&frame.road, std::iter::once(frame)), opts)
}

impl Layout {
    /// Screen position of world point `(x, y)` for an ego at `ego_y`.
    pub(crate) fn to_px(&self, ego_y: f64, x: f64, y: f64) -> (f64, f64) {
        let (l, t, rw, _) = self.road;
        (
            f64::from(l) + f64::from(rw) / 2.0 + (y - ego_y) * self.ppm,
            f64::from(t) + (x - self.x_min) * self.ppm,
        )
    }
}

/// Renders a frame into an RGB8 buffer: `(width, height, pixels)`.
pub fn render_rgb(frame: &FrameView, opts: &RenderOptions) -> Result<(u32, u32, Vec<u8>)> {
    render_in(frame, opts, lateral_extent(&frame.road, std::iter::once(frame)))
}

/// [`render_rgb`] showing the lateral extent `extent`.
fn render_in(
    frame: &FrameView,
    opts: &RenderOptions,
    extent: (f64, f64),
) -> Result<(u32, u32, Vec<u8>)> {
    opts.validate()?;
    check_frame(frame)?;
    crate::ensure_fonts()?;
    let l = layout(extent, opts);
    raster::check_size(l.w as u32, l.h as u32)?;
    let mut buf = vec![0u8; l.w as usize * l.h as usize * 3];
    {
        let root =
            BitMapBackend::with_buffer(&mut buf, (l.w as u32, l.h as u32)).into_drawing_area();
        draw_frame(&root, frame, opts, &l)?;
        root.present().map_err(Error::draw)?;
    }
    Ok((l.w as u32, l.h as u32, buf))
}

fn check_frame(f: &FrameView) -> Result<()> {
    let finite = |v: f64| v.is_finite();
    if !(finite(f.ego.x) && finite(f.ego.y) && finite(f.speed) && finite(f.time_s)) {
        return Err(Error::invalid(
            "frame",
            format!(
                "ego at ({}, {}), speed {}, time {}: not finite",
                f.ego.x, f.ego.y, f.speed, f.time_s
            ),
        ));
    }
    if f.road.lanes == 0
        || f.road.lanes > 32
        || !(f.road.lane_width.is_finite() && f.road.lane_width > 0.5)
    {
        return Err(Error::invalid(
            "road",
            format!("{} lanes of {} m", f.road.lanes, f.road.lane_width),
        ));
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Drawing
// ---------------------------------------------------------------------------------------------

type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;

mod draw;
use draw::draw_frame;
