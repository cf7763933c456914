//! Drawing one frame: the road and its markings, the vehicles with their predicted poses and
//! the logged driver, the grid overlay, the caption, the ticks, the grid panels and the legend.

use super::*;

pub(super) fn font(size: f64, color: RGBColor) -> TextStyle<'static> {
    ("sans-serif", size).into_font().color(&color)
}

pub(super) fn text(area: &Area<'_>, s: &str, pos: (i32, i32), style: TextStyle<'_>) -> Result<()> {
    area.draw(&Text::new(s.to_string(), pos, style)).map_err(Error::draw)
}

pub(super) fn px(p: (f64, f64)) -> (i32, i32) {
    (p.0.round() as i32, p.1.round() as i32)
}

/// The corners of a vehicle's box: front centre `(x, y)`, heading `yaw`, in world metres.
pub(super) fn corners(x: f64, y: f64, yaw: f64, length: f64, width: f64) -> [(f64, f64); 4] {
    let (hx, hy) = (yaw.sin(), yaw.cos()); // heading (x, y)
    let (nx, ny) = (hy, -hx); // to the right
    let hw = width / 2.0;
    let front_l = (x - nx * hw, y - ny * hw);
    let front_r = (x + nx * hw, y + ny * hw);
    let back_r = (front_r.0 - hx * length, front_r.1 - hy * length);
    let back_l = (front_l.0 - hx * length, front_l.1 - hy * length);
    [front_l, front_r, back_r, back_l]
}

pub(super) fn draw_frame(
    root: &Area<'_>,
    f: &FrameView,
    opts: &RenderOptions,
    l: &Layout,
) -> Result<()> {
    root.fill(&BG).map_err(Error::draw)?;
    draw_road(root, f, l)?;
    // The grid overlay, unless the ego is out of view.
    if let Some(g) = &f.grid
        && (l.x_min - 2.0 * g.geometry.lane_width_m..=l.x_max + 2.0 * g.geometry.lane_width_m)
            .contains(&f.ego.x)
    {
        draw_overlay(root, f, g, l)?;
    }
    draw_vehicles(root, f, opts, l)?;
    // Repaint the margins around the road panel: whatever was drawn past its edges goes.
    let (rl, rt, rw, rh) = l.road;
    for r in [
        [(0, 0), (l.w, rt)],
        [(0, rt + rh), (l.w, l.h)],
        [(0, rt), (rl, rt + rh)],
        [(rl + rw, rt), (l.w, rt + rh)],
    ] {
        root.draw(&Rectangle::new(r, BG.filled())).map_err(Error::draw)?;
    }
    root.draw(&Rectangle::new(
        [(rl, rt), (rl + rw, rt + rh)],
        RGBColor(90, 90, 90).stroke_width(1),
    ))
    .map_err(Error::draw)?;
    draw_lane_labels(root, f, l)?;
    if f.ego.x < l.x_min || f.ego.x > l.x_max {
        // The ego is beyond the extent shown: say where, at the panel's edge.
        let below = f.ego.x > l.x_max;
        let edge = if below { l.x_max } else { l.x_min };
        let msg = format!(
            "{} ego {:.1} m {} the road edge",
            if below { "↓" } else { "↑" },
            if below { f.ego.x - f.road.width() } else { -f.ego.x },
            if below { "right of" } else { "left of" }
        );
        let (sx, sy) = l.to_px(f.ego.y, edge, f.ego.y);
        let vpos = if below { VPos::Bottom } else { VPos::Top };
        let dy = if below { -4 } else { 4 };
        let style = font(14.0, ALERT).pos(Pos::new(HPos::Center, vpos));
        text(root, &msg, (sx.round() as i32, sy.round() as i32 + dy), style)?;
    }
    draw_caption(root, f, l)?;
    draw_ticks(root, opts, l)?;
    draw_panels(root, f, l)?;
    draw_legend(root, l)?;
    Ok(())
}

pub(super) fn draw_road(root: &Area<'_>, f: &FrameView, l: &Layout) -> Result<()> {
    let (rl, rt, rw, rh) = l.road;
    root.draw(&Rectangle::new([(rl, rt), (rl + rw, rt + rh)], SHOULDER.filled()))
        .map_err(Error::draw)?;
    let ego_y = f.ego.y;
    let y0 = ego_y - f64::from(rw) / 2.0 / l.ppm - 5.0;
    let y1 = ego_y + f64::from(rw) / 2.0 / l.ppm + 5.0;
    let top = l.to_px(ego_y, 0.0, y0);
    let bottom = l.to_px(ego_y, f.road.width(), y1);
    root.draw(&Rectangle::new([px(top), px(bottom)], ROAD.filled())).map_err(Error::draw)?;
    // Edges: yellow on the left (top), white on the right.
    for (x, c) in [(0.0, EDGE_LEFT), (f.road.width(), MARKING)] {
        let a = px(l.to_px(ego_y, x, y0));
        let b = px(l.to_px(ego_y, x, y1));
        root.draw(&PathElement::new(vec![a, b], c.stroke_width(2))).map_err(Error::draw)?;
    }
    // Lane markings: 10 ft dashes every 40 ft, fixed to the road so that they scroll.
    let dash = 3.048;
    let period = 12.192;
    let first = (y0 / period).floor() * period;
    for lane in 1..f.road.lanes {
        let x = f64::from(lane) * f.road.lane_width;
        let mut y = first;
        while y < y1 {
            let a = px(l.to_px(ego_y, x, y));
            let b = px(l.to_px(ego_y, x, y + dash));
            root.draw(&PathElement::new(vec![a, b], MARKING.stroke_width(2)))
                .map_err(Error::draw)?;
            y += period;
        }
    }
    Ok(())
}

pub(super) fn draw_lane_labels(root: &Area<'_>, f: &FrameView, l: &Layout) -> Result<()> {
    for lane in 0..f.road.lanes {
        let x = (f64::from(lane) + 0.5) * f.road.lane_width;
        let (_, sy) = l.to_px(f.ego.y, x, f.ego.y);
        let style = font(13.0, MUTED).pos(Pos::new(HPos::Right, VPos::Center));
        text(root, &format!("lane {}", lane + 1), (l.road.0 - 6, sy.round() as i32), style)?;
    }
    Ok(())
}

pub(super) fn draw_overlay(root: &Area<'_>, f: &FrameView, g: &GridView, l: &Layout) -> Result<()> {
    let geo = &g.geometry;
    let (rl, lw) = (geo.row_length_m, geo.lane_width_m);
    // Cell (r, c) covers dy ∈ [(6 − r − ½) rl, (6 − r + ½) rl), dx ∈ [(c − 1 − ½) lw, …).
    let cell = |r: usize, c: usize| {
        let dy0 = (EGO_ROW as f64 - r as f64 - 0.5) * rl;
        let dx0 = (c as f64 - EGO_COL as f64 - 0.5) * lw;
        let a = l.to_px(f.ego.y, f.ego.x + dx0, f.ego.y + dy0);
        let b = l.to_px(f.ego.y, f.ego.x + dx0 + lw, f.ego.y + dy0 + rl);
        (px(a), px(b))
    };
    for r in 0..ROWS {
        for c in 0..COLS {
            if g.present[r][c] > 0.0 {
                let (a, b) = cell(r, c);
                root.draw(&Rectangle::new([a, b], GRID_LINE.mix(0.35).filled()))
                    .map_err(Error::draw)?;
            }
        }
    }
    let line = GRID_LINE.mix(0.75).stroke_width(1);
    for r in 0..=ROWS {
        let dy = (EGO_ROW as f64 - r as f64 + 0.5) * rl;
        let x0 = f.ego.x - 1.5 * lw;
        let a = px(l.to_px(f.ego.y, x0, f.ego.y + dy));
        let b = px(l.to_px(f.ego.y, x0 + 3.0 * lw, f.ego.y + dy));
        root.draw(&PathElement::new(vec![a, b], line)).map_err(Error::draw)?;
    }
    for c in 0..=COLS {
        let dx = (c as f64 - 1.5) * lw;
        let y0 = f.ego.y - 6.5 * rl;
        let a = px(l.to_px(f.ego.y, f.ego.x + dx, y0));
        let b = px(l.to_px(f.ego.y, f.ego.x + dx, y0 + 13.0 * rl));
        root.draw(&PathElement::new(vec![a, b], line)).map_err(Error::draw)?;
    }
    Ok(())
}

pub(super) fn polygon(l: &Layout, ego_y: f64, c: [(f64, f64); 4]) -> Vec<(i32, i32)> {
    c.iter().map(|p| px(l.to_px(ego_y, p.0, p.1))).collect()
}

pub(super) fn outline(pts: &[(i32, i32)]) -> Vec<(i32, i32)> {
    let mut v = pts.to_vec();
    if let Some(&p) = pts.first() {
        v.push(p);
    }
    v
}

/// Whether a pixel is near the canvas (within one canvas size of it): shapes reaching further
/// are not drawn, so that absurd coordinates cost nothing.
pub(super) fn near_canvas(l: &Layout, p: (i32, i32)) -> bool {
    (-l.w..=2 * l.w).contains(&p.0) && (-l.h..=2 * l.h).contains(&p.1)
}

/// The leading points of `path` that are near the canvas and finite.
pub(super) fn sane_path(
    l: &Layout,
    ego_y: f64,
    path: impl Iterator<Item = (f64, f64)>,
) -> Vec<(i32, i32)> {
    path.map_while(|(x, y)| {
        let q = l.to_px(ego_y, x, y);
        (q.0.is_finite() && q.1.is_finite()).then(|| px(q)).filter(|&p| near_canvas(l, p))
    })
    .collect()
}

/// Draws a box given by its pixel corners, filled and outlined, unless a corner is far off.
pub(super) fn draw_box(
    root: &Area<'_>,
    l: &Layout,
    pts: &[(i32, i32)],
    fill: RGBAColor,
    edge: RGBAColor,
    edge_width: u32,
) -> Result<bool> {
    if !pts.iter().all(|&p| near_canvas(l, p)) {
        return Ok(false);
    }
    root.draw(&Polygon::new(pts.to_vec(), fill.filled())).map_err(Error::draw)?;
    root.draw(&PathElement::new(outline(pts), edge.stroke_width(edge_width)))
        .map_err(Error::draw)?;
    Ok(true)
}

pub(super) fn finite_pose(x: f64, y: f64, yaw: f64) -> bool {
    x.is_finite() && y.is_finite() && yaw.is_finite()
}

pub(super) fn draw_vehicles(
    root: &Area<'_>,
    f: &FrameView,
    opts: &RenderOptions,
    l: &Layout,
) -> Result<()> {
    let ego_y = f.ego.y;
    let reach = opts.half_window_m + 40.0;
    let visible = |v: &VehicleView| finite_pose(v.x, v.y, v.yaw) && (v.y - ego_y).abs() <= reach;
    // Predictions first, so that the present boxes stay on top.
    for v in f.neighbours.iter().filter(|v| visible(v)) {
        if v.future.len() > 1 {
            let pts = std::iter::once((v.x, v.y)).chain(v.future.iter().map(|p| (p.x, p.y)));
            let path = sane_path(l, ego_y, pts);
            if path.len() > 1 {
                root.draw(&PathElement::new(path, CAR.mix(0.7).stroke_width(1)))
                    .map_err(Error::draw)?;
            }
        }
        for p in v.future.iter().filter(|p| p.tau % opts.predicted_every == 0) {
            if !finite_pose(p.x, p.y, p.yaw) {
                continue;
            }
            let pts = polygon(l, ego_y, corners(p.x, p.y, p.yaw, v.length, v.width));
            let a = 0.45 * f64::from(if p.p.is_finite() { p.p.clamp(0.0, 1.0) } else { 0.0 });
            draw_box(root, l, &pts, CAR.mix(a), CAR_EDGE.mix(a), 1)?;
        }
    }
    // The ego's constant-velocity projection.
    if f.ego.future.len() > 1 {
        let pts =
            std::iter::once((f.ego.x, f.ego.y)).chain(f.ego.future.iter().map(|p| (p.x, p.y)));
        let path = sane_path(l, ego_y, pts);
        if path.len() > 1 {
            root.draw(&PathElement::new(path, EGO.stroke_width(2))).map_err(Error::draw)?;
        }
    }
    for v in f.neighbours.iter().filter(|v| visible(v)) {
        let pts = polygon(l, ego_y, corners(v.x, v.y, v.yaw, v.length, v.width));
        if !draw_box(root, l, &pts, CAR.to_rgba(), CAR_EDGE.to_rgba(), 1)? {
            continue;
        }
        let c = l.to_px(ego_y, v.x, v.y - v.length / 2.0);
        let (rl, _, rw, _) = l.road;
        let inside = c.0 > f64::from(rl + 14) && c.0 < f64::from(rl + rw - 14);
        if v.length * l.ppm >= 26.0 && inside {
            let style =
                font(10.0, RGBColor(255, 255, 255)).pos(Pos::new(HPos::Center, VPos::Center));
            text(root, &v.id.to_string(), px(c), style)?;
        }
    }
    // The recorded driver's logged position: a dashed outline.
    if let Some(g) = f.logged.as_ref().filter(|g| finite_pose(g.x, g.y, g.yaw)) {
        let pts = polygon(l, ego_y, corners(g.x, g.y, g.yaw, g.length, g.width));
        if pts.iter().all(|&p| near_canvas(l, p)) {
            for w in outline(&pts).windows(2) {
                let seg = DashedPathElement::new(w.iter().copied(), 4, 3, EGO_EDGE.stroke_width(1));
                root.draw(&seg).map_err(Error::draw)?;
            }
        }
    }
    let e = &f.ego;
    if e.yaw.is_finite() {
        let pts = polygon(l, ego_y, corners(e.x, e.y, e.yaw, e.length, e.width));
        draw_box(root, l, &pts, EGO.to_rgba(), EGO_EDGE.to_rgba(), 2)?;
    }
    Ok(())
}

pub(super) fn draw_caption(root: &Area<'_>, f: &FrameView, l: &Layout) -> Result<()> {
    text(root, &f.title, (LEFT, 8), font(18.0, TEXT))?;
    let right = format!("t = {:.1} s   frame {}", f.time_s, f.frame);
    text(root, &right, (l.w - RIGHT, 8), font(16.0, TEXT).pos(Pos::new(HPos::Right, VPos::Top)))?;
    let action = match f.action {
        Some(a) => format!("action: {} · {}", a.lateral.label(), a.longitudinal.label()),
        None => "action: –".to_string(),
    };
    let line2 = format!("{action}     ego speed {:.1} m/s ({:.0} km/h)", f.speed, f.speed * 3.6);
    text(root, &line2, (LEFT, 34), font(16.0, TEXT))?;
    if !f.events.is_empty() {
        let ev = f.events.join(" · ");
        text(
            root,
            &ev,
            (l.w - RIGHT, 34),
            font(16.0, ALERT).pos(Pos::new(HPos::Right, VPos::Top)),
        )?;
    }
    Ok(())
}

pub(super) fn draw_ticks(root: &Area<'_>, opts: &RenderOptions, l: &Layout) -> Result<()> {
    let (rl, _, rw, _) = l.road;
    let centre = f64::from(rl) + f64::from(rw) / 2.0;
    let step = if opts.half_window_m > 120.0 {
        50.0
    } else if opts.half_window_m > 40.0 {
        20.0
    } else {
        10.0
    };
    // Ticks strictly inside the window, so that the end labels are not cut.
    let n = ((opts.half_window_m - 1e-6) / step).floor() as i32;
    for k in -n..=n {
        let d = f64::from(k) * step;
        let x = (centre + d * l.ppm).round() as i32;
        root.draw(&PathElement::new(
            vec![(x, l.ticks_top), (x, l.ticks_top + 5)],
            MUTED.stroke_width(1),
        ))
        .map_err(Error::draw)?;
        let label = if k == 0 { "ego".to_string() } else { format!("{:+.0} m", d) };
        text(
            root,
            &label,
            (x, l.ticks_top + 7),
            font(12.0, MUTED).pos(Pos::new(HPos::Center, VPos::Top)),
        )?;
    }
    let arrow = "direction of travel →";
    text(
        root,
        arrow,
        (l.w - RIGHT, l.ticks_top + 7),
        font(12.0, MUTED).pos(Pos::new(HPos::Right, VPos::Top)),
    )?;
    Ok(())
}

/// Colour of a cell value `v` between white and `hot`, on a square-root scale (so that the
/// small neighbour values of the future channels still show).
pub(super) fn shade(v: f32, hot: RGBColor) -> RGBColor {
    let t = f64::from(v.clamp(0.0, 1.0)).sqrt();
    let mix = |a: u8, b: u8| (f64::from(a) + (f64::from(b) - f64::from(a)) * t).round() as u8;
    RGBColor(mix(255, hot.0), mix(255, hot.1), mix(255, hot.2))
}

pub(super) fn draw_panels(root: &Area<'_>, f: &FrameView, l: &Layout) -> Result<()> {
    let Some(g) = &f.grid else {
        let msg = "no context grid for this frame";
        return text(root, msg, (LEFT, l.panels_top), font(14.0, MUTED));
    };
    let panel_w = l.cell_w * ROWS as i32;
    let future_title = if g.mode.uses_future() {
        "predicted: max over t+0.1 … t+3 s".to_string()
    } else {
        format!("predicted: none ({} grid)", g.mode.name())
    };
    let panels = [
        ("present occupancy (t)", &g.present, CAR, LEFT),
        (future_title.as_str(), &g.future_max, FUTURE_HOT, LEFT + panel_w + 40),
    ];
    for (title, values, hot, x0) in panels {
        text(root, title, (x0, l.panels_top), font(14.0, TEXT))?;
        let top = l.panels_top + PANEL_TITLE_H;
        for (r, row) in values.iter().enumerate() {
            for (c, &v) in row.iter().enumerate() {
                // Row 0 (furthest ahead) at the right, col 0 (left lane) at the top.
                let cx = x0 + (ROWS - 1 - r) as i32 * l.cell_w;
                let cy = top + c as i32 * CELL_H;
                root.draw(&Rectangle::new(
                    [(cx, cy), (cx + l.cell_w, cy + CELL_H)],
                    shade(v, hot).filled(),
                ))
                .map_err(Error::draw)?;
                root.draw(&Rectangle::new(
                    [(cx, cy), (cx + l.cell_w, cy + CELL_H)],
                    RGBColor(200, 200, 200).stroke_width(1),
                ))
                .map_err(Error::draw)?;
                if v > 0.0 && l.cell_w >= 24 {
                    let s = if v >= 0.995 {
                        "1".to_string()
                    } else if v >= 0.1 {
                        format!("{v:.2}")
                    } else {
                        format!("{:.2}", v).trim_start_matches('0').to_string()
                    };
                    let fg = if f64::from(v).sqrt() > 0.6 { RGBColor(255, 255, 255) } else { TEXT };
                    let style = font(10.5, fg).pos(Pos::new(HPos::Center, VPos::Center));
                    text(root, &s, (cx + l.cell_w / 2, cy + CELL_H / 2), style)?;
                }
            }
        }
        // The ego's cell.
        let ex = x0 + (ROWS - 1 - EGO_ROW) as i32 * l.cell_w;
        let ey = top + EGO_COL as i32 * CELL_H;
        root.draw(&Rectangle::new(
            [(ex + 1, ey + 1), (ex + l.cell_w - 1, ey + CELL_H - 1)],
            EGO.stroke_width(2),
        ))
        .map_err(Error::draw)?;
        let style = font(11.0, MUTED).pos(Pos::new(HPos::Right, VPos::Top));
        text(root, "ahead →", (x0 + panel_w, l.panels_top + 1), style)?;
    }
    Ok(())
}

pub(super) fn draw_legend(root: &Area<'_>, l: &Layout) -> Result<()> {
    let y = l.legend_top + 12;
    let mut x = LEFT;
    let style = font(13.0, TEXT).pos(Pos::new(HPos::Left, VPos::Center));
    let item = |x: &mut i32, draw: &dyn Fn(i32) -> Result<()>, label: &str| -> Result<()> {
        draw(*x)?;
        text(root, label, (*x + 30, y), style.clone())?;
        let (w, _) = root.estimate_text_size(label, &style).unwrap_or((label.len() as u32 * 7, 0));
        *x += 30 + w as i32 + 22;
        Ok(())
    };
    let boxed = |fill: RGBAColor, edge: RGBAColor| {
        move |x: i32| -> Result<()> {
            root.draw(&Rectangle::new([(x, y - 6), (x + 24, y + 6)], fill.filled()))
                .map_err(Error::draw)?;
            root.draw(&Rectangle::new([(x, y - 6), (x + 24, y + 6)], edge.stroke_width(1)))
                .map_err(Error::draw)
        }
    };
    item(&mut x, &boxed(EGO.to_rgba(), EGO_EDGE.to_rgba()), "ego")?;
    item(&mut x, &boxed(CAR.to_rgba(), CAR_EDGE.to_rgba()), "other vehicle")?;
    item(&mut x, &boxed(CAR.mix(0.5), CAR_EDGE.mix(0.5)), "predicted at 1/2/3 s (opacity P(τ))")?;
    let dashed = |x: i32| -> Result<()> {
        for (a, b) in [
            ((x, y - 6), (x + 24, y - 6)),
            ((x + 24, y - 6), (x + 24, y + 6)),
            ((x + 24, y + 6), (x, y + 6)),
            ((x, y + 6), (x, y - 6)),
        ] {
            root.draw(&DashedPathElement::new([a, b], 4, 3, EGO_EDGE.stroke_width(1)))
                .map_err(Error::draw)?;
        }
        Ok(())
    };
    item(&mut x, &dashed, "logged driver")?;
    item(&mut x, &boxed(GRID_LINE.mix(0.35), GRID_LINE.mix(0.9)), "13×3 grid, occupied now")?;
    Ok(())
}
