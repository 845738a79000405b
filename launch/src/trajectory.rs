//! `trajectory.png` and `trajectory.csv` of a recorded run: paths, obstacles, the target
//! pattern before and after the kill, and the kill moment.

use lab::plot::{register_font, PlotError};
use plotters::prelude::*;
use std::path::Path;
use world::formation::pattern;
use world::record::RunRecord;

fn disc(c: [f64; 2], r: f64, n: usize) -> Vec<(f64, f64)> {
    (0..n)
        .map(|k| {
            let a = 2.0 * std::f64::consts::PI * k as f64 / n as f64;
            (c[0] + r * a.cos(), c[1] + r * a.sin())
        })
        .collect()
}

/// One row of `trajectory.csv`: a follower at a tick.
#[derive(serde::Serialize)]
struct TrajectoryRow {
    tick: u64,
    id: usize,
    alive: u8,
    x: f64,
    y: f64,
    vx: f64,
    vy: f64,
    formation_error: f64,
    mode: u32,
}

/// Writes the trajectory CSV: one row per tick and follower.
pub fn write_csv(rec: &RunRecord, path: &Path) -> Result<(), PlotError> {
    let io = |source| PlotError::Io {
        path: path.display().to_string(),
        source,
    };
    let mut w = csv::Writer::from_path(path).map_err(|e| io(e.into()))?;
    for f in &rec.frames {
        for i in 0..f.pos.len() {
            w.serialize(TrajectoryRow {
                tick: f.tick,
                id: i,
                alive: f.alive[i] as u8,
                x: f.pos[i][0],
                y: f.pos[i][1],
                vx: f.vel[i][0],
                vy: f.vel[i][1],
                formation_error: f.formation_error,
                mode: f.modes[i],
            })
            .map_err(|e| io(e.into()))?;
        }
    }
    w.flush().map_err(io)
}

/// Draws the trajectory figure.
pub fn draw_trajectory(rec: &RunRecord, path: &Path) -> Result<(), PlotError> {
    register_font();
    let err = |e: &dyn std::fmt::Display| PlotError::Draw {
        path: path.display().to_string(),
        detail: e.to_string(),
    };
    let n = rec.summary.n_followers;
    // The arena square, widened where a large swarm's outer ring reaches past it (the arena
    // has no walls).
    let shape = world::formation::Shape::of(&rec.config.formation);
    let tv = rec.scenario.target();
    let reach = tv.x.abs().max(tv.y.abs())
        + world::formation::outer_radius(n, shape)
        + 2.0 * rec.config.physics.agent_radius;
    let h = rec.config.arena.half_size.max(reach);
    let root = BitMapBackend::new(path, (900, 940)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let target = rec.scenario.target;
    let title = format!(
        "{n} followers, seed {}, target ({:.0}, {:.0})",
        rec.scenario.seed, target[0], target[1]
    );
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 24))
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(-h..h, -h..h)
        .map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .x_desc("x (m)")
        .y_desc("y (m)")
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(|e| err(&e))?;

    for o in &rec.scenario.obstacles {
        chart
            .draw_series(std::iter::once(Polygon::new(
                disc(o.pos, o.radius, 40),
                RGBColor(200, 60, 50).filled(),
            )))
            .map_err(|e| err(&e))?;
    }
    // Target patterns: for N at the start, for N-1 after each death.
    let mut sizes = vec![n];
    sizes.extend((1..=rec.deaths.len()).map(|k| n - k));
    for (k, size) in sizes.iter().enumerate() {
        let color = if k == 0 {
            BLACK
        } else {
            RGBColor(120, 120, 120)
        };
        let label = format!("pattern for {size}");
        chart
            .draw_series(
                pattern(*size, tv, shape)
                    .into_iter()
                    .map(|q| Circle::new((q.x, q.y), 6 + 3 * k as i32, color.stroke_width(2))),
            )
            .map_err(|e| err(&e))?
            .label(label)
            .legend(move |(x, y)| Circle::new((x, y), 5, color.stroke_width(2)));
    }
    for i in 0..n {
        let color = Palette99::pick(i).to_rgba();
        let path_pts: Vec<(f64, f64)> = rec
            .frames
            .iter()
            .filter(|f| f.alive[i])
            .map(|f| (f.pos[i][0], f.pos[i][1]))
            .collect();
        chart
            .draw_series(LineSeries::new(path_pts.clone(), color.stroke_width(2)))
            .map_err(|e| err(&e))?;
        if let Some(&(x, y)) = path_pts.first() {
            chart
                .draw_series(std::iter::once(Rectangle::new(
                    [(x - 0.05, y - 0.05), (x + 0.05, y + 0.05)],
                    color.filled(),
                )))
                .map_err(|e| err(&e))?;
        }
        if let Some(&(x, y)) = path_pts.last() {
            chart
                .draw_series(std::iter::once(Circle::new((x, y), 4, color.filled())))
                .map_err(|e| err(&e))?;
        }
    }
    for d in &rec.deaths {
        if let Some(f) = rec.frames.iter().find(|f| f.tick == d.tick) {
            let p = f.pos[d.id];
            chart
                .draw_series(std::iter::once(Cross::new(
                    (p[0], p[1]),
                    10,
                    BLACK.stroke_width(3),
                )))
                .map_err(|e| err(&e))?
                .label(format!("follower {} dead, tick {}", d.id, d.tick))
                .legend(|(x, y)| Cross::new((x, y), 6, BLACK.stroke_width(2)));
            chart
                .draw_series(std::iter::once(Text::new(
                    format!("dead at tick {}", d.tick),
                    (p[0] + 0.12, p[1] + 0.12),
                    ("sans-serif", 16),
                )))
                .map_err(|e| err(&e))?;
        }
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerLeft)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 16))
        .draw()
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))?;
    Ok(())
}
