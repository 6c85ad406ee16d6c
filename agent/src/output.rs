//! Trajectory output: the CSV file and the SVG figures.

use std::io::{self, Write};
use std::path::{Path, PathBuf};

use plotters::prelude::*;
use zmpc_recording::{TableRow, write_table};

use crate::simulate::{Sample, Trajectory};

/// Writes the trajectory as CSV, with the columns of [`zmpc_recording::write_table`]
/// (for the cart-pendulum: `k,t,r,x,xdot,theta,thetadot,u,du,cost,status,iterations`).
/// `cost` is empty, and `status` is `fallback_plan`, `fallback_law` or `fallback_hold`,
/// for a sample whose force came from a fallback. For a session with an estimator,
/// columns `xhat0…` follow the state columns: the x̂(k) the controller used (empty for a
/// fallback's sample), while the state columns keep the true state.
pub fn write_csv(trajectory: &Trajectory, out: impl Write) -> io::Result<()> {
    let rows: Vec<TableRow<'_>> = trajectory
        .samples
        .iter()
        .map(|sample| TableRow {
            k: sample.k as u64,
            t: sample.t,
            r: &sample.r,
            y: &sample.y,
            state: &sample.state,
            state_estimate: sample.state_estimate.as_deref(),
            u: &sample.u,
            du: &sample.du,
            cost: sample.cost,
            status: sample.source.as_str(),
            iterations: sample.iterations,
            times: None,
        })
        .collect();
    write_table(&rows, &trajectory.state_names, out)
}

/// Why the outputs of a run could not be written.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    /// The CSV file could not be created or written.
    #[error("cannot write {path}: {source}")]
    Csv {
        /// The CSV file.
        path: PathBuf,
        /// The IO error.
        source: io::Error,
    },
    /// A figure could not be drawn.
    #[error(transparent)]
    Plot(#[from] PlotError),
}

/// What [`write_outputs`] wrote.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct WrittenOutputs {
    /// The CSV file, if one was asked for.
    pub csv: Option<PathBuf>,
    /// The SVG figures.
    pub figures: Vec<PathBuf>,
}

/// Writes the trajectory CSV to `csv` and the figures into `figures_dir`, each when
/// asked for.
pub fn write_outputs(
    trajectory: &Trajectory,
    csv: Option<&Path>,
    figures_dir: Option<&Path>,
    title: &str,
) -> Result<WrittenOutputs, OutputError> {
    let mut written = WrittenOutputs::default();
    if let Some(path) = csv {
        let csv_error = |source| OutputError::Csv {
            path: path.to_path_buf(),
            source,
        };
        let file = std::fs::File::create(path).map_err(csv_error)?;
        write_csv(trajectory, io::BufWriter::new(file)).map_err(csv_error)?;
        written.csv = Some(path.to_path_buf());
    }
    if let Some(dir) = figures_dir {
        written.figures = write_figures(trajectory, dir, title)?;
    }
    Ok(written)
}

/// Why the figures could not be drawn.
#[derive(Debug, thiserror::Error)]
#[error("cannot draw {path}: {reason}")]
pub struct PlotError {
    /// The figure being drawn.
    path: PathBuf,
    /// What the drawing backend reported.
    reason: String,
}

/// Writes `position.svg` (cart position and reference), `angle.svg`, `force.svg` and
/// `cost.svg` into `dir`, in the spirit of the paper's Figs. 4–7. Returns their paths.
pub fn write_figures(trajectory: &Trajectory, dir: &Path, title: &str) -> Result<Vec<PathBuf>, PlotError> {
    std::fs::create_dir_all(dir).map_err(|error| PlotError {
        path: dir.to_path_buf(),
        reason: error.to_string(),
    })?;
    let state = |index: usize| move |s: &Sample| s.state.get(index).copied().unwrap_or(f64::NAN);
    let output_name = trajectory.state_names[0].clone();
    let mut figures: Vec<(&str, String, &str, Vec<Series>)> = vec![(
        "position.svg",
        format!("{title}: cart position"),
        "position [m]",
        vec![
            Series::new(&output_name, &BLUE, trajectory, state(0)),
            Series::new("reference", &RED, trajectory, |s| s.r[0]).held(),
        ],
    )];
    if trajectory.state_names.get(2).map(String::as_str) == Some("theta") {
        figures.push((
            "angle.svg",
            format!("{title}: pendulum angle"),
            "theta [rad]",
            vec![Series::new("theta", &BLUE, trajectory, state(2))],
        ));
    }
    figures.push((
        "force.svg",
        format!("{title}: force"),
        "u [N]",
        vec![Series::new("u", &BLUE, trajectory, |s| s.u[0]).held()],
    ));
    figures.push((
        "cost.svg",
        format!("{title}: optimal cost"),
        "J",
        vec![Series::new("J", &BLUE, trajectory, |s| s.cost.unwrap_or(f64::NAN))],
    ));
    figures
        .into_iter()
        .map(|(file, caption, y_label, series)| {
            let path = dir.join(file);
            draw(&path, &caption, y_label, &series)
                .map_err(|reason| PlotError {
                    path: path.clone(),
                    reason,
                })
                .map(|()| path)
        })
        .collect()
}

/// One line of a figure.
struct Series {
    /// Legend text.
    label: String,
    /// Line colour.
    colour: RGBColor,
    /// (t, value) points.
    points: Vec<(f64, f64)>,
}

impl Series {
    fn new(label: &str, colour: &RGBColor, trajectory: &Trajectory, value: impl Fn(&Sample) -> f64) -> Self {
        // Samples without a value (the cost of a fallback step) leave a gap.
        let points = trajectory
            .samples
            .iter()
            .map(|s| (s.t, value(s)))
            .filter(|(_, v)| v.is_finite())
            .collect();
        Self {
            label: label.to_string(),
            colour: *colour,
            points,
        }
    }

    /// Draws the values as held from one sample to the next (zero-order hold), as a
    /// staircase, which is what the plant sees of a force or a set-point.
    fn held(mut self) -> Self {
        let mut stairs = Vec::with_capacity(2 * self.points.len());
        for pair in self.points.windows(2) {
            stairs.push(pair[0]);
            stairs.push((pair[1].0, pair[0].1));
        }
        stairs.extend(self.points.last());
        self.points = stairs;
        self
    }
}

fn draw(path: &Path, caption: &str, y_label: &str, series: &[Series]) -> Result<(), String> {
    let all = series.iter().flat_map(|line| line.points.iter());
    let (mut t_max, mut y_min, mut y_max) = (0.0f64, f64::INFINITY, f64::NEG_INFINITY);
    for &(t, y) in all {
        t_max = t_max.max(t);
        y_min = y_min.min(y);
        y_max = y_max.max(y);
    }
    if !(y_min.is_finite() && y_max.is_finite()) {
        (y_min, y_max) = (-1.0, 1.0);
    }
    let margin = ((y_max - y_min) * 0.08).max(1e-9);
    let root = SVGBackend::new(path, (900, 420)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| e.to_string())?;
    let mut chart = ChartBuilder::on(&root)
        .caption(caption, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(70)
        .build_cartesian_2d(0.0..t_max.max(1e-9), (y_min - margin)..(y_max + margin))
        .map_err(|e| e.to_string())?;
    chart
        .configure_mesh()
        .x_desc("t [s]")
        .y_desc(y_label)
        .draw()
        .map_err(|e| e.to_string())?;
    for line in series {
        let colour = line.colour;
        chart
            .draw_series(LineSeries::new(line.points.iter().copied(), colour.stroke_width(2)))
            .map_err(|e| e.to_string())?
            .label(line.label.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(|e| e.to_string())?;
    root.present().map_err(|e| e.to_string())
}
