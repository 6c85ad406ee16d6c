//! `zmpc-agent identify`: a recording's plant and sensor noise ([`zmpc_identify`]),
//! the session config to run with them, and a figure of the measurements beside the
//! identified model's simulation of each window.

use std::path::Path;

use plotters::prelude::*;
use zmpc_identify::{CartOptions, Experiment, Identification, IdentifyError};
use zmpc_proto::{Plant, SessionConfig};
use zmpc_recording::{Recording, state_names};

/// Which model to identify.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
#[value(rename_all = "snake_case")]
pub enum PlantKind {
    /// The physical parameters of eq. (5)–(6).
    CartPendulum,
    /// A discrete (A, B) of the recording's order.
    StateSpace,
}

/// What identification needs besides the recording.
#[derive(Debug, Clone)]
pub struct IdentifyOptions {
    /// The model; `None`: the recorded plant's kind.
    pub plant: Option<PlantKind>,
    /// The cart's fit.
    pub cart: CartOptions,
}

/// The identification of a recording and the config it makes.
#[derive(Debug, Clone)]
pub struct Identified {
    /// What was found.
    pub identification: Identification,
    /// The recorded configuration at the first sample.
    pub recorded: SessionConfig,
    /// The recording's runs.
    pub experiment: Experiment,
}

impl Identified {
    /// The recorded config with the identified plant and measurement noise.
    pub fn config(&self) -> SessionConfig {
        self.identification.config(&self.recorded)
    }
}

/// Identifies the plant of `recording`.
pub fn identify(recording: &Recording, options: &IdentifyOptions) -> Result<Identified, IdentifyError> {
    let experiment = Experiment::from_recording(recording)?;
    let kind = options.plant.unwrap_or(match experiment.config.plant {
        Plant::CartPendulum(_) => PlantKind::CartPendulum,
        // A model's recording is fitted by a linear model, as a state-space plant's.
        Plant::StateSpace(_) | Plant::Model(_) => PlantKind::StateSpace,
    });
    let identification = match kind {
        PlantKind::CartPendulum => zmpc_identify::identify_cart(&experiment, &options.cart)?,
        PlantKind::StateSpace => zmpc_identify::identify_state_space(&experiment, options.cart.window)?,
    };
    Ok(Identified {
        identification,
        recorded: experiment.config.clone(),
        experiment,
    })
}

/// Draws each measured state, measured and simulated, one panel each, into `path`.
pub fn write_figure(identified: &Identified, path: &Path) -> Result<(), String> {
    let experiment = &identified.experiment;
    let ts = experiment.config.ts;
    let first_seq = experiment.segments.first().map_or(0, |segment| segment.first_seq);
    let time = |seq: u64| (seq.saturating_sub(first_seq)) as f64 * ts;
    let names = state_names(&experiment.config.plant);
    let panels = experiment.measured.len().max(1);
    let root = SVGBackend::new(path, (1000, 260 * panels as u32)).into_drawing_area();
    root.fill(&WHITE).map_err(|error| error.to_string())?;
    for (slot, (area, &index)) in root
        .split_evenly((panels, 1))
        .iter()
        .zip(&experiment.measured)
        .enumerate()
    {
        let measured: Vec<Vec<(f64, f64)>> = experiment
            .segments
            .iter()
            .map(|segment| {
                segment
                    .y
                    .iter()
                    .enumerate()
                    .map(|(k, y)| (time(segment.first_seq + k as u64), y[slot]))
                    .collect()
            })
            .collect();
        let simulated: Vec<Vec<(f64, f64)>> = identified
            .identification
            .windows
            .iter()
            .map(|window| {
                window
                    .states
                    .iter()
                    .enumerate()
                    .map(|(j, state)| (time(window.first_seq + j as u64), state[index]))
                    .collect()
            })
            .collect();
        let points = || measured.iter().chain(&simulated).flatten();
        let t_max = points().map(|point| point.0).fold(1e-9, f64::max);
        let (low, high) = points().fold((f64::INFINITY, f64::NEG_INFINITY), |(low, high), point| {
            (low.min(point.1), high.max(point.1))
        });
        let (low, high) = if low.is_finite() { (low, high) } else { (-1.0, 1.0) };
        let margin = ((high - low) * 0.08).max(1e-9);
        let name = names.get(index).cloned().unwrap_or_else(|| format!("x{index}"));
        let mut chart = ChartBuilder::on(area)
            .caption(format!("{name}: measured and identified model"), ("sans-serif", 18))
            .margin(10)
            .x_label_area_size(32)
            .y_label_area_size(70)
            .build_cartesian_2d(0.0..t_max, (low - margin)..(high + margin))
            .map_err(|error| error.to_string())?;
        chart
            .configure_mesh()
            .x_desc("t [s]")
            .y_desc(name)
            .draw()
            .map_err(|error| error.to_string())?;
        for (lines, colour, label) in [
            (&measured, BLACK.mix(0.45), "measured"),
            (&simulated, RED.mix(0.9), "model"),
        ] {
            for (n, line) in lines.iter().enumerate() {
                let series = chart
                    .draw_series(LineSeries::new(line.iter().copied(), colour.stroke_width(1)))
                    .map_err(|error| error.to_string())?;
                if n == 0 {
                    series
                        .label(label)
                        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2)));
                }
            }
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(|error| error.to_string())?;
    }
    root.present().map_err(|error| error.to_string())
}
