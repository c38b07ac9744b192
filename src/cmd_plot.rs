//! `dpail plot RUN_DIR`: the run's pictures. `learning_curves.png` (loss and its two terms,
//! the expert error gap, against iteration and wall-clock, with evaluation points when the run
//! has them) and `trajectories.png` like the paper's Figures 1 and 6, the expert demonstrations
//! beside the policy's evaluation rollouts (mazes: walls, start, goals as stars; HalfCheetah and
//! Walker2d: x over time; Ant and AntGoal: x–y paths).

use std::path::{Path, PathBuf};

use anyhow::Context;
use dpail_config::RunConfig;
use dpail_env::maze::MazeLayout;
use plotters::prelude::*;
use plotters::style::FontStyle;

#[derive(clap::Args, Debug)]
pub struct PlotArgs {
    /// The run folder.
    pub run: PathBuf,
}

const FONT: &[u8] = include_bytes!(env!("DPAIL_PLOT_FONT"));

pub(crate) fn register_font() {
    use std::sync::Once;
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

type Err = Box<dyn std::error::Error + Send + Sync>;

pub(crate) fn err(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("{e}")
}

pub(crate) const MODE_COLORS: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

pub(crate) fn read_jsonl(path: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

pub(crate) fn series(rows: &[serde_json::Value], x: &str, y: &str) -> Vec<(f64, f64)> {
    rows.iter()
        .filter_map(|r| Some((r.get(x)?.as_f64()?, r.get(y)?.as_f64()?)))
        .collect()
}

fn range(v: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for x in v {
        lo = lo.min(x);
        hi = hi.max(x);
    }
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    if hi - lo < 1e-9 {
        return (lo - 0.5, hi + 0.5);
    }
    let pad = (hi - lo) * 0.05;
    (lo - pad, hi + pad)
}

/// One curve: its legend name, its points and its colour.
type Curve<'a> = (&'a str, Vec<(f64, f64)>, RGBColor);

type Chart<'a, 'b> = ChartContext<
    'a,
    BitMapBackend<'b>,
    Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
>;

/// A titled chart over `x` × `y` with its mesh, what `draw` puts on it, then the legend.
fn chart_panel(
    area: &DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>,
    title: &str,
    (xlabel, ylabel): (&str, &str),
    (x, y): ((f64, f64), (f64, f64)),
    draw: impl FnOnce(&mut Chart<'_, '_>) -> Result<(), Err>,
) -> Result<(), Err> {
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(x.0..x.1, y.0..y.1)?;
    chart
        .configure_mesh()
        .x_desc(xlabel)
        .y_desc(ylabel)
        .label_style(("sans-serif", 14))
        .draw()?;
    draw(&mut chart)?;
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .draw()?;
    Ok(())
}

pub(crate) fn panel(
    area: &DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>,
    title: &str,
    xlabel: &str,
    lines: &[Curve<'_>],
) -> Result<(), Err> {
    let xr = range(lines.iter().flat_map(|l| l.1.iter().map(|p| p.0)));
    let yr = range(lines.iter().flat_map(|l| l.1.iter().map(|p| p.1)));
    chart_panel(area, title, (xlabel, ""), (xr, yr), |chart| {
        for (name, pts, color) in lines {
            let c = *color;
            chart
                .draw_series(LineSeries::new(pts.iter().copied(), c.stroke_width(2)))?
                .label(*name)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2))
                });
            if pts.len() <= 40 {
                chart.draw_series(pts.iter().map(|&p| Circle::new(p, 3, c.filled())))?;
            }
        }
        Ok(())
    })
}

/// Learning curves from metrics.jsonl (and evals.jsonl, when present).
pub fn learning_curves(run: &Path, out: &Path) -> anyhow::Result<()> {
    register_font();
    let m = read_jsonl(&run.join("metrics.jsonl"));
    anyhow::ensure!(
        !m.is_empty(),
        "{}: no metrics yet",
        run.join("metrics.jsonl").display()
    );
    let evals = read_jsonl(&run.join("evals.jsonl"));
    let minutes: Vec<serde_json::Value> = m
        .iter()
        .map(|r| {
            let mut r = r.clone();
            r["wall_min"] = (r["wall_s"].as_f64().unwrap_or(0.0) / 60.0).into();
            r
        })
        .collect();
    let root = BitMapBackend::new(out, (1400, 900)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let panels = root.split_evenly((2, 2));
    let blue = MODE_COLORS[0];
    let orange = MODE_COLORS[1];
    let green = MODE_COLORS[2];
    if m[0].get("iteration").is_none() && m[0].get("step").is_some() {
        // A Diffusion-BC run (`dpail bc`): its loss per saved step.
        let (top, bottom) = root.split_vertically(450);
        panel(
            &top,
            "Diffusion-BC loss (Eq. 3)",
            "gradient step",
            &[("loss", series(&m, "step", "loss"), blue)],
        )
        .map_err(err)?;
        panel(
            &bottom,
            "loss against wall-clock",
            "minutes",
            &[("loss", series(&minutes, "wall_min", "loss"), blue)],
        )
        .map_err(err)?;
        root.present().map_err(err)?;
        return Ok(());
    }
    // The same statistics under each online method's names: DPAIL's bound, ASAF's exact
    // log-likelihood ratio S_θ − S_old, or GAIL's PPO surrogate and discriminator.
    let method = method_of(run);
    let names = match method.as_str() {
        "asaf" => [
            "ASAF loss (minimised)",
            "cross-entropy terms (maximised)",
            "expert, log D",
            "generated, log(1 - D)",
            "expert log-ratio S_theta - S_old",
        ],
        "gail" | "infogail" | "drail" | "diffail" => [
            "PPO clipped surrogate loss (minimised)",
            "discriminator's terms",
            "expert, log D",
            "generated, log(1 - D)",
            "expert logit of D",
        ],
        _ => [
            "DPAIL loss (minimised)",
            "surrogate terms (maximised)",
            "expert, Eq. 9",
            "generated, Eq. 10",
            "expert error gap e_old - e_theta",
        ],
    };
    panel(
        &panels[0],
        names[0],
        "iteration",
        &[("loss", series(&m, "iteration", "loss"), blue)],
    )
    .map_err(err)?;
    panel(
        &panels[1],
        names[1],
        "iteration",
        &[
            (names[2], series(&m, "iteration", "l_expert"), orange),
            (names[3], series(&m, "iteration", "l_generated"), green),
        ],
    )
    .map_err(err)?;
    if evals.is_empty() && matches!(method.as_str(), "gail" | "infogail" | "drail" | "diffail") {
        panel(
            &panels[2],
            "the discriminator's mean logit",
            "iteration",
            &[
                (
                    "expert pairs",
                    series(&m, "iteration", "gap_expert"),
                    orange,
                ),
                (
                    "generated pairs",
                    series(&m, "iteration", "gap_generated"),
                    green,
                ),
            ],
        )
        .map_err(err)?;
    } else if evals.is_empty() {
        panel(
            &panels[2],
            names[4],
            "iteration",
            &[(
                "gap on expert windows",
                series(&m, "iteration", "gap_expert"),
                blue,
            )],
        )
        .map_err(err)?;
    } else {
        panel(
            &panels[2],
            "evaluation",
            "iteration",
            &[
                ("score", series(&evals, "iteration", "score"), blue),
                (
                    "mode entropy",
                    series(&evals, "iteration", "entropy"),
                    orange,
                ),
            ],
        )
        .map_err(err)?;
    }
    if method == "infogail" {
        // What the codes carry: the posterior's bound on I(c; s, a) against its ceiling ln K.
        panel(
            &panels[3],
            "code information, ln K + mean log Q(c | s, a) (nats)",
            "iteration",
            &[
                (
                    "mutual information bound",
                    series(&m, "iteration", "mutual_information"),
                    blue,
                ),
                (
                    "entropy of the mean posterior",
                    series(&m, "iteration", "code_entropy"),
                    orange,
                ),
            ],
        )
        .map_err(err)?;
    } else if matches!(method.as_str(), "gail" | "drail" | "diffail") {
        // PPO has no sigmoid terms: the policy's step size instead.
        panel(
            &panels[3],
            "policy gradient norm (before the clip)",
            "iteration",
            &[("norm", series(&m, "iteration", "grad_norm"), blue)],
        )
        .map_err(err)?;
    } else if m.iter().any(|r| r.get("arg_generated").is_some()) {
        // Where the terms sit on their sigmoids: above 10 a window gives no gradient.
        let quantile = |key: &str, k: usize| -> Vec<(f64, f64)> {
            m.iter()
                .filter_map(|r| Some((r["iteration"].as_f64()?, r.get(key)?.get(k)?.as_f64()?)))
                .collect()
        };
        let pale = |c: RGBColor| {
            let half = |v: u8| ((u16::from(v) + 255) / 2) as u8;
            RGBColor(half(c.0), half(c.1), half(c.2))
        };
        panel(
            &panels[3],
            "sigmoid arguments (saturated above 10)",
            "iteration",
            &[
                ("generated, 10 %", quantile("arg_generated", 0), pale(green)),
                ("generated, median", quantile("arg_generated", 1), green),
                ("generated, 90 %", quantile("arg_generated", 2), pale(green)),
                ("expert, median", quantile("arg_expert", 1), orange),
            ],
        )
        .map_err(err)?;
    } else {
        panel(
            &panels[3],
            "loss against wall-clock",
            "minutes",
            &[("loss", series(&minutes, "wall_min", "loss"), blue)],
        )
        .map_err(err)?;
    }
    root.present().map_err(err)?;
    Ok(())
}

fn maze_panel(
    area: &DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>,
    layout: &MazeLayout,
    title: &str,
    paths: &[(usize, Vec<(f64, f64)>)],
) -> Result<(), Err> {
    let rows = layout.rows.len() as f64;
    let cols = layout.rows[0].len() as f64;
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 22))
        .margin(10)
        .build_cartesian_2d(-0.5..cols - 0.5, -0.5..rows - 0.5)?;
    // x (the maze's row index) runs down the picture, y (column) across, as D4RL draws it.
    let at = |x: f64, y: f64| (y, rows - 1.0 - x);
    for (r, line) in layout.rows.iter().enumerate() {
        for (c, ch) in line.chars().enumerate() {
            if ch == '#' {
                let (px, py) = at(r as f64, c as f64);
                chart.draw_series(std::iter::once(Rectangle::new(
                    [(px - 0.5, py - 0.5), (px + 0.5, py + 0.5)],
                    RGBColor(60, 60, 60).filled(),
                )))?;
            }
        }
    }
    for (mode, pts) in paths {
        let c = MODE_COLORS[mode % MODE_COLORS.len()];
        chart.draw_series(LineSeries::new(
            pts.iter().map(|&(x, y)| at(x, y)),
            c.mix(0.7).stroke_width(2),
        ))?;
    }
    let (sx, sy) = at(layout.start[0] as f64, layout.start[1] as f64);
    chart.draw_series(std::iter::once(Circle::new((sx, sy), 9, BLACK.filled())))?;
    for (g, goal) in layout.goals.iter().enumerate() {
        let (gx, gy) = at(goal[0] as f64, goal[1] as f64);
        let c = MODE_COLORS[g % MODE_COLORS.len()];
        chart.draw_series(std::iter::once(star((gx, gy), 0.35, c)))?;
    }
    Ok(())
}

fn star(center: (f64, f64), r: f64, color: RGBColor) -> Polygon<(f64, f64)> {
    let pts: Vec<(f64, f64)> = (0..10)
        .map(|k| {
            let a = std::f64::consts::PI / 2.0 + k as f64 * std::f64::consts::PI / 5.0;
            let rr = if k % 2 == 0 { r } else { r * 0.45 };
            (center.0 + rr * a.cos(), center.1 + rr * a.sin())
        })
        .collect();
    Polygon::new(pts, color.filled())
}

/// Expert demonstrations beside the policy's evaluation rollouts (first seed).
pub fn maze_trajectories(run: &Path, cfg: &RunConfig, out: &Path) -> anyhow::Result<()> {
    register_font();
    let layout = MazeLayout::by_name(cfg.env()).context("not a maze")?;
    let expert = crate::cmd_eval::expert_for(run, cfg)?;
    let expert_paths = episode_points(&expert, |s| (f64::from(s[0]), f64::from(s[1])));
    let policy_paths = eval_paths(run);
    let cols = layout.rows[0].len() as u32;
    let rows = layout.rows.len() as u32;
    let cell = 70;
    let root =
        BitMapBackend::new(out, (2 * cols * cell + 40, rows * cell + 60)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let halves = root.split_evenly((1, 2));
    maze_panel(
        &halves[0],
        &layout,
        &format!("expert ({} demos)", expert_paths.len()),
        &expert_paths,
    )
    .map_err(err)?;
    let title = if policy_paths.is_empty() {
        "policy (run dpail eval first)".to_string()
    } else {
        format!("policy ({} evaluation episodes)", policy_paths.len())
    };
    maze_panel(&halves[1], &layout, &title, &policy_paths).map_err(err)?;
    root.present().map_err(err)?;
    Ok(())
}

/// The goals to mark on a locomotion picture: AntGoal's eight, none for the others.
fn goal_marks(env: &str) -> Vec<(f64, f64)> {
    if env == "antgoal-v3" {
        dpail_env::antgoal_goals()
            .iter()
            .map(|g| (g[0], g[1]))
            .collect()
    } else {
        Vec::new()
    }
}

/// One point per state of every episode of `ds`, with the episode's mode.
fn episode_points(
    ds: &dpail_data::Dataset,
    point: impl Fn(&[f32]) -> (f64, f64),
) -> Vec<(usize, Vec<(f64, f64)>)> {
    let o = ds.meta.obs_dim;
    ds.episodes
        .iter()
        .map(|e| (e.mode, e.observations.chunks_exact(o).map(&point).collect()))
        .collect()
}

/// The x–y paths of the run's evaluation rollouts (`eval_trajectories.json`, written by
/// `dpail eval`: its first seed), with their modes; empty before any evaluation.
fn eval_paths(run: &Path) -> Vec<(usize, Vec<(f64, f64)>)> {
    eval_rollouts(run)
        .into_iter()
        .map(|r| (r.mode, r.path))
        .collect()
}

/// One evaluation episode as `eval_trajectories.json` holds it.
struct Rollout {
    /// A latent-conditioned policy's code (None for a policy without codes).
    code: Option<usize>,
    mode: usize,
    path: Vec<(f64, f64)>,
}

/// The evaluation rollouts of `eval_paths`, with each episode's latent code.
fn eval_rollouts(run: &Path) -> Vec<Rollout> {
    let rollouts: Vec<serde_json::Value> =
        std::fs::read_to_string(run.join("eval_trajectories.json"))
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok())
            .unwrap_or_default();
    rollouts
        .iter()
        .map(|r| {
            let code = r["code"].as_u64().map(|c| c as usize);
            let mode = r["mode"].as_u64().unwrap_or(0) as usize;
            let pts = r["xy"]
                .as_array()
                .map(|a| {
                    a.iter()
                        .filter_map(|p| Some((p.get(0)?.as_f64()?, p.get(1)?.as_f64()?)))
                        .collect()
                })
                .unwrap_or_default();
            Rollout {
                code,
                mode,
                path: pts,
            }
        })
        .collect()
}

/// A latent-conditioned maze policy's evaluation rollouts, one panel per code (the paths
/// coloured by the goal they ended nearest): whether each code picks one goal.
pub fn maze_latent_codes(run: &Path, cfg: &RunConfig, out: &Path) -> anyhow::Result<()> {
    register_font();
    let layout = MazeLayout::by_name(cfg.env()).context("not a maze")?;
    let rollouts = eval_rollouts(run);
    let k = cfg.latent_codes();
    let cols = layout.rows[0].len() as u32;
    let rows = layout.rows.len() as u32;
    let cell = 50;
    // At most four panels a row (InfoGAIL's 8 codes: two rows of four).
    let (grid_rows, grid_cols) = (k.div_ceil(4), k.min(4));
    let root = BitMapBackend::new(
        out,
        (
            grid_cols as u32 * cols * cell + 40,
            grid_rows as u32 * (rows * cell + 60),
        ),
    )
    .into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    for (z, area) in root
        .split_evenly((grid_rows, grid_cols))
        .iter()
        .take(k)
        .enumerate()
    {
        let paths: Vec<(usize, Vec<(f64, f64)>)> = rollouts
            .iter()
            .filter(|r| r.code == Some(z))
            .map(|r| (r.mode, r.path.clone()))
            .collect();
        let title = format!("code {z} ({} episodes)", paths.len());
        maze_panel(area, &layout, &title, &paths).map_err(err)?;
    }
    root.present().map_err(err)?;
    Ok(())
}

/// The paper's Figure 1 for a locomotion task, expert demonstrations beside the policy's
/// evaluation rollouts, coloured by mode: the planar runners' x over time (both directions
/// show when both modes are learned), the Ants' x–y paths with AntGoal's goals marked.
pub fn locomotion_trajectories(run: &Path, cfg: &RunConfig, out: &Path) -> anyhow::Result<()> {
    register_font();
    let kind = dpail_env::LocomotionKind::by_name(cfg.env()).context("not a locomotion task")?;
    let planar = matches!(
        kind,
        dpail_env::LocomotionKind::HalfCheetah | dpail_env::LocomotionKind::Walker2d
    );
    let dt = dpail_env::spec_of(cfg.env())?.dt;
    // Ground positions (x, y) over an episode, drawn as x over time or as a path.
    let curve = |pts: Vec<(f64, f64)>| -> Vec<(f64, f64)> {
        if planar {
            pts.iter()
                .enumerate()
                .map(|(t, p)| (t as f64 * dt, p.0))
                .collect()
        } else {
            pts
        }
    };
    let expert = crate::cmd_eval::expert_for(run, cfg)?;
    let expert_curves: Vec<(usize, Vec<(f64, f64)>)> = episode_points(&expert, |s| {
        let g = kind.ground_position(&[f64::from(s[0]), f64::from(s[1])]);
        (g[0], g[1])
    })
    .into_iter()
    .map(|(m, pts)| (m, curve(pts)))
    .collect();
    let policy_curves: Vec<(usize, Vec<(f64, f64)>)> = eval_paths(run)
        .into_iter()
        .map(|(m, pts)| (m, curve(pts)))
        .collect();
    let goals = goal_marks(cfg.env());
    let labels = if planar {
        ("time (s)", "x (m)")
    } else {
        ("x (m)", "y (m)")
    };
    // One scale for both panels, so the policy's reach reads against the expert's.
    let both: Vec<(usize, Vec<(f64, f64)>)> = expert_curves
        .iter()
        .chain(&policy_curves)
        .cloned()
        .collect();
    let axes = Some(curves_range(&both, &goals));
    let root = BitMapBackend::new(out, (1200, 520)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let halves = root.split_evenly((1, 2));
    let title = |who: &str| format!("{}: {who}", cfg.env());
    episodes_panel(
        &halves[0],
        &title(&format!("expert ({} demos)", expert_curves.len())),
        labels,
        &expert_curves,
        &goals,
        axes,
    )
    .map_err(err)?;
    let policy_title = if policy_curves.is_empty() {
        "policy (run dpail eval first)".to_string()
    } else {
        format!("policy ({} evaluation episodes)", policy_curves.len())
    };
    episodes_panel(
        &halves[1],
        &title(&policy_title),
        labels,
        &policy_curves,
        &goals,
        axes,
    )
    .map_err(err)?;
    root.present()
        .with_context(|| format!("writing {}", out.display()))?;
    Ok(())
}

/// Draws every picture the run supports; returns their paths.
pub fn plot_run(run: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let cfg = RunConfig::load(&run.join("config.toml"), &[])?;
    let mut out = Vec::new();
    let curves = run.join("learning_curves.png");
    learning_curves(run, &curves)?;
    out.push(curves);
    let t = run.join("trajectories.png");
    if cfg.env().starts_with("maze2d") {
        maze_trajectories(run, &cfg, &t)?;
    } else {
        locomotion_trajectories(run, &cfg, &t)?;
    }
    out.push(t);
    if cfg.latent_codes() > 0 && cfg.env().starts_with("maze2d") {
        let codes = run.join("latent_codes.png");
        maze_latent_codes(run, &cfg, &codes)?;
        out.push(codes);
    }
    Ok(out)
}

pub fn plot(args: PlotArgs) -> anyhow::Result<()> {
    let files = plot_run(&args.run)?;
    outln!(
        "{}",
        serde_json::json!({ "pictures": files.iter().map(|p| p.display().to_string()).collect::<Vec<_>>() })
    )?;
    Ok(())
}

/// The x and y ranges that hold every curve's points and every mark.
fn curves_range(
    curves: &[(usize, Vec<(f64, f64)>)],
    marks: &[(f64, f64)],
) -> ((f64, f64), (f64, f64)) {
    let points = || {
        curves
            .iter()
            .flat_map(|c| c.1.iter().copied())
            .chain(marks.iter().copied())
    };
    (range(points().map(|p| p.0)), range(points().map(|p| p.1)))
}

/// One panel of per-episode curves, coloured by mode, with one legend entry per mode, on the
/// given axes (default: the ones that hold its curves).
fn episodes_panel(
    area: &DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>,
    title: &str,
    labels: (&str, &str),
    curves: &[(usize, Vec<(f64, f64)>)],
    marks: &[(f64, f64)],
    axes: Option<((f64, f64), (f64, f64))>,
) -> Result<(), Err> {
    let axes = axes.unwrap_or_else(|| curves_range(curves, marks));
    chart_panel(area, title, labels, axes, |chart| {
        let mut labelled = std::collections::BTreeSet::new();
        for (mode, pts) in curves {
            let c = MODE_COLORS[mode % MODE_COLORS.len()];
            let series = chart.draw_series(LineSeries::new(
                pts.iter().copied(),
                c.mix(0.7).stroke_width(1),
            ))?;
            if labelled.insert(*mode) {
                series.label(format!("mode {mode}")).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2))
                });
            }
        }
        for (g, &m) in marks.iter().enumerate() {
            chart.draw_series(std::iter::once(star(
                m,
                0.6,
                MODE_COLORS[g % MODE_COLORS.len()],
            )))?;
        }
        Ok(())
    })
}

/// `dpail demos plot`: a locomotion dataset's episodes over time (see the subcommand's help).
pub fn dataset_picture(ds: &dpail_data::Dataset, out: &Path) -> anyhow::Result<()> {
    register_font();
    let o = ds.meta.obs_dim;
    let ant = matches!(ds.meta.env.as_str(), "ant-v3" | "antgoal-v3");
    if ds.meta.env.starts_with("maze2d") {
        anyhow::bail!("{}: a maze dataset; `dpail plot` draws mazes", ds.meta.env);
    }
    let dt = dpail_env::spec_of(&ds.meta.env)?.dt;
    let per_step = |f: &dyn Fn(&[f32]) -> f64| -> Vec<(usize, Vec<(f64, f64)>)> {
        ds.episodes
            .iter()
            .map(|e| {
                let pts = (0..e.len())
                    .map(|t| (t as f64 * dt, f(&e.observations[t * o..(t + 1) * o])))
                    .collect();
                (e.mode, pts)
            })
            .collect()
    };
    let root = BitMapBackend::new(out, (1500, 460)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let panels = root.split_evenly((1, 3));
    let title = |what: &str| format!("{}: {what}", ds.meta.env);
    if ant {
        // qpos = x, y, z, quaternion (w, x, y, z), 8 joints.
        let paths = episode_points(ds, |s| (f64::from(s[0]), f64::from(s[1])));
        let goals = goal_marks(&ds.meta.env);
        episodes_panel(
            &panels[0],
            &title("x–y paths"),
            ("x (m)", "y (m)"),
            &paths,
            &goals,
            None,
        )
        .map_err(err)?;
        episodes_panel(
            &panels[1],
            &title("torso height"),
            ("time (s)", "z (m)"),
            &per_step(&|s| s[2] as f64),
            &[],
            None,
        )
        .map_err(err)?;
        // The torso's tilt from upright: the angle between its z axis and the world's.
        let tilt = |s: &[f32]| {
            let qpos: Vec<f64> = s[..7].iter().map(|&v| f64::from(v)).collect();
            dpail_env::LocomotionKind::Ant.tilt(&qpos)
        };
        episodes_panel(
            &panels[2],
            &title("torso tilt"),
            ("time (s)", "rad"),
            &per_step(&tilt),
            &[],
            None,
        )
        .map_err(err)?;
    } else {
        // qpos = rootx, rootz, rooty (the pitch), then the joints.
        episodes_panel(
            &panels[0],
            &title("root x"),
            ("time (s)", "x (m)"),
            &per_step(&|s| s[0] as f64),
            &[],
            None,
        )
        .map_err(err)?;
        episodes_panel(
            &panels[1],
            &title("torso pitch"),
            ("time (s)", "rad"),
            &per_step(&|s| s[2] as f64),
            &[],
            None,
        )
        .map_err(err)?;
        episodes_panel(
            &panels[2],
            &title("torso height"),
            ("time (s)", "z (m)"),
            &per_step(&|s| s[1] as f64),
            &[],
            None,
        )
        .map_err(err)?;
    }
    root.present()
        .with_context(|| format!("writing {}", out.display()))?;
    Ok(())
}

/// The run's `learner.method` ("dpail" when its config names none or cannot be read: the
/// labels are all that depends on it).
fn method_of(run: &Path) -> String {
    std::fs::read_to_string(run.join("config.toml"))
        .ok()
        .and_then(|t| t.parse::<toml::Table>().ok())
        .and_then(|t| {
            t.get("learner")?
                .get("method")?
                .as_str()
                .map(str::to_string)
        })
        .unwrap_or_else(|| "dpail".into())
}
