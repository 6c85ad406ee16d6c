//! Identification from recordings made by `simulate --record`: a cart whose friction
//! and pendulum are 30 % off the datasheet, run closed loop with a PRBS excitation
//! and measured by noisy, quantised encoders of x and θ only.

use zmpc_agent::{IdentifyOptions, PlantKind, Summary, identify, replay, scenario, simulate, simulate_recorded};
use zmpc_identify::{CartOptions, IdentifyError};
use zmpc_proto::{CartPendulumParams, Plant, Scenario, SessionConfig, decode_json};
use zmpc_recording::Recording;

/// The lab cart of `agent/scenarios/lab-cart-identify.json`: Table I with the cart
/// friction and the pendulum mass 30 % higher (the inertia about the pivot following
/// the mass, I = Is + m·l²), run closed loop on the datasheet's session with a ±2 N
/// PRBS, its x and θ read by quantised, noisy encoders.
fn lab_scenario() -> Scenario {
    scenario::load(concat!(env!("CARGO_MANIFEST_DIR"), "/scenarios/lab-cart-identify.json")).expect("scenario")
}

fn true_cart() -> CartPendulumParams {
    match lab_scenario().plant {
        Some(Plant::CartPendulum(params)) => params,
        other => panic!("{other:?}"),
    }
}

/// The sensors: quantisation steps and noise standard deviations of x and θ.
const QUANTISE: [f64; 2] = [2e-5, 0.0015];
const NOISE: [f64; 2] = [2e-4, 2e-3];

fn recording_of(scenario: &Scenario) -> Recording {
    let (_, recording) = simulate_recorded(scenario).expect("runs");
    // Through the file, as the command line reads it.
    let mut bytes = std::io::Cursor::new(Vec::new());
    recording.write_mcap(&mut bytes).expect("writes");
    Recording::from_mcap(bytes.get_ref()).expect("reads")
}

fn cart_options(fixed: &[&str]) -> IdentifyOptions {
    IdentifyOptions {
        plant: Some(PlantKind::CartPendulum),
        cart: CartOptions {
            fixed: fixed.iter().map(|name| name.to_string()).collect(),
            ..CartOptions::default()
        },
    }
}

#[test]
fn an_excited_closed_loop_recording_identifies_the_cart_and_its_sensors() {
    let scenario = lab_scenario();
    let datasheet = scenario.session.clone();
    assert_eq!(
        scenario.measurement.as_ref().and_then(|m| m.quantise.clone()),
        Some(QUANTISE.to_vec())
    );
    assert_eq!(
        scenario.measurement.as_ref().and_then(|m| m.noise.clone()),
        Some(NOISE.to_vec())
    );
    let truth = true_cart();
    let table_i = CartPendulumParams::default();
    assert!((truth.cart_friction / table_i.cart_friction - 1.3).abs() < 1e-12);
    assert!((truth.pendulum_mass / table_i.pendulum_mass - 1.3).abs() < 1e-12);
    let own_inertia = |params: &CartPendulumParams| params.inertia - params.pendulum_mass * params.length.powi(2);
    assert!((own_inertia(&truth) - own_inertia(&table_i)).abs() < 1e-9);
    let recording = recording_of(&scenario);
    // The pendulum's own friction hardly shows in 2 min of data; the datasheet's is
    // right here, and held.
    let identified =
        identify(&recording, &cart_options(&["gravity", "length", "pendulum_friction"])).expect("identifies");
    eprintln!("{}", identified.identification);
    let true_values = [
        ("cart_mass", truth.cart_mass),
        ("pendulum_mass", truth.pendulum_mass),
        ("inertia", truth.inertia),
        ("cart_friction", truth.cart_friction),
    ];
    for (name, true_value) in true_values {
        let estimate = identified
            .identification
            .estimates
            .iter()
            .find(|estimate| estimate.name == name)
            .expect("estimated");
        let error = estimate.standard_error.expect("free");
        let off = (estimate.value - true_value).abs();
        assert!(
            off <= 0.05 * true_value,
            "{name}: {} against {true_value}",
            estimate.value
        );
        assert!(
            off <= 3.0 * error,
            "{name}: {} ± {error} misses {true_value}",
            estimate.value
        );
    }
    // The noise of each encoder, quantisation included (q²/12).
    for (fit, (q, sigma)) in identified.identification.states.iter().zip(QUANTISE.iter().zip(NOISE)) {
        let true_std = (sigma * sigma + q * q / 12.0).sqrt();
        assert!(
            (fit.noise_std / true_std - 1.0).abs() < 0.2,
            "state {}: {} against {true_std}",
            fit.state,
            fit.noise_std
        );
        assert!(fit.one_step_rms.is_none(), "velocities are not measured");
    }
    let config = identified.config();
    let noise = config
        .estimator
        .as_ref()
        .and_then(|estimator| estimator.measurement_noise.clone());
    assert_eq!(
        noise,
        Some(
            identified
                .identification
                .states
                .iter()
                .map(|fit| fit.noise_std.powi(2))
                .collect()
        )
    );

    // The identified config replays the recording (every sample answered) ...
    let replayed = replay(&recording, Some(&config), 1e-9).expect("replays");
    assert_eq!(replayed.compared(), recording.steps.len());
    // ... and holds the true cart closer to its set-points than the datasheet's.
    let tracking = |session: SessionConfig| {
        let run = simulate(&Scenario {
            session,
            excite: None,
            ..scenario.clone()
        })
        .expect("runs");
        Summary::of(&run).tracking_rms
    };
    let (datasheet, identified_rms) = (tracking(datasheet), tracking(config));
    eprintln!("tracking rms: datasheet {datasheet} m, identified {identified_rms} m");
    assert!(
        identified_rms < datasheet,
        "identified {identified_rms} m, datasheet {datasheet} m"
    );
}

#[test]
fn a_run_that_never_leaves_the_upright_is_refused_by_name() {
    let mut scenario = lab_scenario();
    scenario.steps = 400;
    scenario.excite = None;
    scenario.reference = vec![zmpc_proto::SetPointChange::scalar(0.0, 0.0)];
    scenario.measurement = None;
    let recording = recording_of(&scenario);
    match identify(&recording, &cart_options(&["gravity", "length"])) {
        Err(IdentifyError::NotIdentifiable { names, .. }) => {
            assert!(names.contains(&"cart_friction".to_string()), "{names:?}");
            let message = identify(&recording, &cart_options(&["gravity", "length"]))
                .expect_err("refused")
                .to_string();
            assert!(message.contains("--excite prbs:AMPLITUDE"), "{message}");
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn what_cannot_be_identified_says_why() {
    let mut scenario = lab_scenario();
    scenario.steps = 200;
    let recording = recording_of(&scenario);
    // M, m and l only appear as M + m and m·l.
    let error = identify(&recording, &cart_options(&["gravity"])).expect_err("refused");
    assert!(matches!(error, IdentifyError::Structural(_)), "{error}");
    assert!(error.to_string().contains("M + m and m·l"), "{error}");
    let error = identify(&recording, &cart_options(&["gravity", "mass"])).expect_err("refused");
    assert!(
        matches!(error, IdentifyError::UnknownParameter(ref name) if name == "mass"),
        "{error}"
    );

    // A recording without Measurements.
    let mut empty = recording.clone();
    empty.steps.clear();
    let error = identify(&empty, &cart_options(&["length"])).expect_err("refused");
    assert_eq!(error, IdentifyError::NoMeasurements);

    // A Measurement of another plant's size.
    let mut misfit = recording.clone();
    misfit.steps[5].measurement.measured = Some(vec![0.0; 3]);
    let error = identify(&misfit, &cart_options(&["length"])).expect_err("refused");
    assert!(
        matches!(
            error,
            IdentifyError::Shape {
                expected: 2,
                got: 3,
                ..
            }
        ),
        "{error}"
    );

    // A truncated file.
    let mut bytes = std::io::Cursor::new(Vec::new());
    recording.write_mcap(&mut bytes).expect("writes");
    let bytes = bytes.into_inner();
    assert!(Recording::from_mcap(&bytes[..bytes.len() / 2]).is_err());

    // Too short a run.
    let mut short = recording.clone();
    short.steps.truncate(4);
    let error = identify(&short, &cart_options(&["length"])).expect_err("refused");
    assert!(matches!(error, IdentifyError::TooFewSamples { .. }), "{error}");
}

#[test]
fn a_state_space_recording_identifies_its_discrete_model() {
    let text = br#"{"session": {"plant": {"state_space": {"a": [[0, 1], [-2, -0.5]], "b": [[0], [1]], "c": [[1, 0]]}},
                                "rw": 0.01},
                    "steps": 600, "reference": [[0, 0], [10, 1], [30, -0.5], [45, 0]], "excite": "prbs:1",
                    "measurement": {"measured": [0, 1], "noise": [1e-3, 1e-3], "seed": 5}}"#;
    let scenario: Scenario = decode_json(text, usize::MAX).expect("scenario");
    let recording = recording_of(&scenario);
    let error = identify(&recording, &cart_options(&["length"])).expect_err("not a cart");
    assert!(matches!(error, IdentifyError::WrongPlant { .. }), "{error}");
    let identified = identify(
        &recording,
        &IdentifyOptions {
            plant: None,
            cart: CartOptions::default(),
        },
    )
    .expect("identifies");
    let Plant::StateSpace(model) = &identified.identification.plant else {
        panic!("{:?}", identified.identification.plant);
    };
    assert!(model.discrete);
    assert_eq!(model.c, vec![vec![1.0, 0.0]]);
    // The truth: the recorded continuous model, discretised by zero-order hold.
    let controller =
        zmpc_control::Controller::new(&scenario::with_estimator(scenario.clone()).session).expect("builds");
    let (a, b) = controller.discrete_model();
    let estimates = &identified.identification.estimates;
    let truth = a
        .row_iter()
        .flat_map(|row| row.iter().copied().collect::<Vec<_>>())
        .chain(b.iter().copied());
    for (estimate, true_value) in estimates.iter().zip(truth) {
        let error = estimate.standard_error.expect("free");
        let off = (estimate.value - true_value).abs();
        assert!(
            off < 0.01 && off <= 4.0 * error,
            "{}: {} ± {error} against {true_value}",
            estimate.name,
            estimate.value
        );
    }
    for fit in &identified.identification.states {
        assert!(
            (fit.noise_std / 1e-3 - 1.0).abs() < 0.2,
            "state {}: {}",
            fit.state,
            fit.noise_std
        );
        assert!(fit.one_step_rms.is_some());
    }
    // From the first state alone, (A, B) is not unique.
    let mut partial = scenario;
    let sensor = partial.measurement.as_mut().expect("a sensor");
    sensor.measured = vec![0];
    sensor.noise = Some(vec![1e-3]);
    let options = IdentifyOptions {
        plant: None,
        cart: CartOptions::default(),
    };
    let error = identify(&recording_of(&partial), &options).expect_err("refused");
    assert!(
        matches!(error, IdentifyError::Structural(_)) && error.to_string().contains("not unique"),
        "{error}"
    );
}
