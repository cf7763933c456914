//! Writes the example images of `docs/images` from the embedded real US-101 excerpt:
//!
//! - `render-rule.gif`: a rule-based episode, every 2nd step, up to 100 frames;
//! - `render-frame.png`: one frame of it;
//! - `example-line.png` / `.svg`: constant-velocity prediction RMSE by horizon, for three
//!   history lengths;
//! - `example-bars.png`: uncomfortable % and near-collision % of the rule-based policy, the
//!   reactive planner and the logged human decisions over every episode, with bootstrap 95 %
//!   intervals.
//!
//! ```sh
//! cargo run --release -p pmp-viz --example docs_images -- [--vehicle ID] [--out DIR] \
//!     [--gif-frame-png FILE]
//! ```
//!
//! The GIF is the same file as `pmp render --vehicle 1597 --policy rule --every 2
//! --max-frames 100 --out docs/images/render-rule.gif` writes (the vehicle is picked: its
//! first 200 rule-based steps stay on the road, change lanes and have the most neighbours).
//! `--gif-frame-png` also writes the GIF's middle frame, decoded, as a PNG to look at.

use std::path::PathBuf;
use std::sync::Arc;

use pmp_common::action::{Action, ActionConfig};
use pmp_common::env::{Env, EnvConfig, Scenario};
use pmp_common::evaluate::evaluate_policy;
use pmp_common::labels::LabelConfig;
use pmp_common::metrics::{MetricsAccumulator, Stat, Subset, bootstrap_ci};
use pmp_common::ngsim::{self, ParseOptions};
use pmp_common::policy::{Policy, Reactive, RuleBased};
use pmp_common::predict::{ConstantVelocity, PredictionCache, rmse_by_horizon};
use pmp_viz::{BarGroup, RecordOptions, Series};

/// Plays the logged driver's human decision at each step.
struct Human;

impl Policy for Human {
    fn name(&self) -> &str {
        "human"
    }
    fn act(&mut self, env: &Env) -> Action {
        env.row().map(|r| env.scenario().labels.human[r]).unwrap_or(Action::CRUISE)
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let manifest = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let root = manifest.parent().map(PathBuf::from).unwrap_or(manifest);
    let mut out = root.join("docs/images");
    let mut vehicle: Option<u32> = None;
    let mut gif_frame_png: Option<PathBuf> = None;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--out" => out = PathBuf::from(args.next().ok_or("--out needs a directory")?),
            "--vehicle" => vehicle = Some(args.next().ok_or("--vehicle needs an id")?.parse()?),
            "--gif-frame-png" => {
                gif_frame_png =
                    Some(PathBuf::from(args.next().ok_or("--gif-frame-png needs a file")?))
            }
            other => return Err(format!("unknown argument {other}").into()),
        }
    }
    let data = root.join("data/ngsim/us101-0750-0805-subset.csv.gz");
    let (ds, _) = ngsim::load_one(&[data], &ParseOptions::default())?;
    let preds = PredictionCache::build(&ds, &ConstantVelocity::default())?;
    let rmse_rows: Vec<(usize, Vec<f64>)> = [1usize, 5, 10]
        .iter()
        .map(|&h| {
            let cv = ConstantVelocity { history: h };
            let cache = PredictionCache::build(&ds, &cv)?;
            let horizons: Vec<usize> = (1..=30).collect();
            Ok((h, rmse_by_horizon(&ds, &cache, &horizons)))
        })
        .collect::<Result<_, pmp_common::Error>>()?;
    let sc = Arc::new(Scenario::new(ds, preds, &LabelConfig::default(), &ActionConfig::default())?);
    std::fs::create_dir_all(&out)?;

    // Line chart.
    let series: Vec<Series> = rmse_rows
        .iter()
        .map(|(h, r)| {
            let pts = r.iter().enumerate().map(|(k, &v)| ((k + 1) as f64 * 0.1, v)).collect();
            Series::new(format!("constant velocity, {h}-step history"), pts)
        })
        .collect();
    let [png, svg] = pmp_viz::png_and_svg(&out.join("example-line"), |p| {
        pmp_viz::line_chart(
            &series,
            "Prediction RMSE on the US-101 excerpt",
            "horizon (s)",
            "RMSE (m)",
            p,
        )
    })?;
    println!("wrote {} and {}", png.display(), svg.display());

    // Bar chart: metrics per policy with bootstrap intervals.
    let cfg = EnvConfig::default();
    let policies: Vec<(&str, MetricsAccumulator)> = vec![
        ("rule based", evaluate_policy(&sc, &cfg, || RuleBased)?),
        ("reactive", evaluate_policy(&sc, &cfg, Reactive::default)?),
        ("human decisions", evaluate_policy(&sc, &cfg, || Human)?),
    ];
    let mut groups: Vec<BarGroup> = Vec::new();
    for (label, stat) in
        [("uncomfortable %", Stat::UncomfortablePct), ("near collision %", Stat::NearCollisionPct)]
    {
        let bars = policies
            .iter()
            .map(|(name, acc)| {
                let m = acc.finish();
                let ci = bootstrap_ci(acc.episodes(), stat, Subset::All, 1000, 1, 0.95);
                (name.to_string(), stat.of(&m.all), Some(ci))
            })
            .collect();
        groups.push((label.to_string(), bars));
    }
    let bars = out.join("example-bars.png");
    pmp_viz::bar_chart(
        &groups,
        &format!(
            "Policies on all {} episodes (bootstrap 95 % CI)",
            policies[0].1.finish().episodes
        ),
        "% of steps",
        &bars,
    )?;
    println!("wrote {}", bars.display());

    // Episode render.
    let ds = &sc.ds;
    let vehicle = match vehicle {
        Some(v) => v,
        None => pick_vehicle(&sc).ok_or("no vehicle with a long enough episode")?,
    };
    let track = ds.track_index(vehicle).ok_or_else(|| format!("no vehicle {vehicle}"))? as u32;
    let mut env = Env::new(Arc::clone(&sc), cfg);
    let title = format!("vehicle {vehicle} · rule-based policy · {}", ds.name);
    let opts = RecordOptions { every: 2, max_frames: Some(100), title, ..RecordOptions::default() };
    let mut rule = RuleBased;
    let rec = pmp_viz::record_episode(&mut env, track, &opts, |env, _| rule.act(env))?;
    let gif = out.join("render-rule.gif");
    pmp_viz::render_gif(&rec.frames, &gif, 10.0)?;
    println!(
        "wrote {} ({} frames of {} steps played, episode {} steps; {} near-collision and {} off-road steps; ego x {:.1} to {:.1} m)",
        gif.display(),
        rec.frames.len(),
        rec.steps,
        rec.episode_steps,
        rec.near_collisions,
        rec.off_road,
        rec.frames.iter().map(|f| f.ego.x).fold(f64::INFINITY, f64::min),
        rec.frames.iter().map(|f| f.ego.x).fold(f64::NEG_INFINITY, f64::max),
    );
    if let Some(p) = &gif_frame_png {
        // The GIF's middle frame as a viewer composes it, to look at.
        let (w, h, frames) = pmp_viz::read_gif_frames(&gif)?;
        let mid = frames.get(frames.len() / 2).ok_or("the GIF has no frame")?;
        write_rgb_png(p, w, h, mid)?;
        println!("wrote {} (GIF frame {} of {})", p.display(), frames.len() / 2, frames.len());
    }
    // The frame with the most neighbours in view among the middle half.
    let n = rec.frames.len();
    let frame = rec.frames[n / 4..(3 * n / 4).max(n / 4 + 1)]
        .iter()
        .max_by_key(|f| f.neighbours.iter().filter(|v| (v.y - f.ego.y).abs() < 60.0).count())
        .ok_or("no frame")?;
    let png = out.join("render-frame.png");
    pmp_viz::render_png(frame, &png)?;
    println!("wrote {} (frame {})", png.display(), frame.frame);
    Ok(())
}

/// Writes RGB8 pixels as a PNG (through a one-frame render path of the library's encoder).
fn write_rgb_png(
    p: &std::path::Path,
    w: u32,
    h: u32,
    rgb: &[u8],
) -> Result<(), Box<dyn std::error::Error>> {
    let file = std::io::BufWriter::new(std::fs::File::create(p)?);
    let mut enc = png::Encoder::new(file, w, h);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header()?.write_image_data(rgb)?;
    Ok(())
}

/// A vehicle whose first 200 rule-based steps stay on the road, change lanes, and have many
/// neighbours in view.
fn pick_vehicle(sc: &Arc<Scenario>) -> Option<u32> {
    let ds = &sc.ds;
    let mut env = Env::new(Arc::clone(sc), EnvConfig::default());
    let mut obs = pmp_common::grid::ContextGrid::new();
    let mut best: Option<(f64, u32)> = None;
    for ep in sc.episodes() {
        let t = ds.tracks[ep as usize];
        if (t.len as usize) < 30 + 210 || env.reset(ep, &mut obs).is_err() {
            continue;
        }
        let (mut off_road, mut seen) = (0usize, 0usize);
        let mut lanes = std::collections::BTreeSet::new();
        for k in 0..200 {
            let (Some((x, y)), Some(frame)) = (env.ego_position(), env.frame()) else { break };
            lanes.insert((x / pmp_common::units::LANE_WIDTH_M).floor() as i64);
            if k % 10 == 0 {
                seen += ds
                    .near(frame, y as f32, 60.0)
                    .iter()
                    .filter(|o| o.track != ep && (f64::from(o.y) - y).abs() <= 60.0)
                    .count();
            }
            let a = RuleBased.act(&env);
            match env.step(a, &mut obs) {
                Ok(s) => {
                    off_road += usize::from(s.outcome.off_road);
                    if s.done {
                        break;
                    }
                }
                Err(_) => break,
            }
        }
        if off_road > 0 {
            continue;
        }
        let score = seen as f64 / 20.0 + if lanes.len() > 1 { 3.0 } else { 0.0 };
        if best.is_none_or(|b| score > b.0) {
            best = Some((score, t.vehicle));
        }
    }
    best.map(|b| b.1)
}
