//! Why a recording identifies nothing.

/// Why identification failed, or refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IdentifyError {
    /// The recording has no Measurements.
    #[error("the recording has no Measurements")]
    NoMeasurements,
    /// The recording has no configuration to take the plant's structure from.
    #[error("the recording has no configuration")]
    NoConfig,
    /// A Measurement's values do not match the recorded plant.
    #[error("the Measurement of seq {seq} has {got} measured values, the recorded session's plant {expected}")]
    Shape {
        /// Its seq.
        seq: u64,
        /// What the configuration says.
        expected: usize,
        /// What the Measurement holds.
        got: usize,
    },
    /// A Measurement asks the server to predict (`lead`): its state is older than its sample.
    #[error(
        "the Measurement of seq {seq} has a lead: a recording of the server-compensated policy does not say when each force acted"
    )]
    Lead {
        /// Its seq.
        seq: u64,
    },
    /// The recorded plant is not the one asked for.
    #[error("the recording's plant is {recorded}, not {asked}")]
    WrongPlant {
        /// What the recording's configuration has.
        recorded: String,
        /// What was asked for.
        asked: &'static str,
    },
    /// Too few consecutive samples.
    #[error(
        "the recording has {samples} usable samples in runs of consecutive ones; identification needs at least {needed}"
    )]
    TooFewSamples {
        /// The usable samples.
        samples: usize,
        /// The least number.
        needed: usize,
    },
    /// A parameter to fix is not one of the plant's.
    #[error("--fix: {0:?} is not a parameter of the cart-pendulum ({names})", names = crate::cart::PARAMETER_NAMES.join(", "))]
    UnknownParameter(String),
    /// The equations cannot tell the free parameters apart, whatever the data.
    #[error("{0}")]
    Structural(String),
    /// The recording does not excite the plant enough to tell these parameters.
    #[error(
        "the recording does not excite the plant enough to identify {}: {reason}; hold them at the config's values (add {} to --fix) or record a run with `--excite prbs:AMPLITUDE` or set-point changes",
        names.join(", "),
        names.join(",")
    )]
    NotIdentifiable {
        /// The parameters.
        names: Vec<String>,
        /// What was found.
        reason: String,
    },
    /// The fit failed.
    #[error("the least-squares fit failed: {0}")]
    Fit(String),
}
