//! The offline closed loop against the independent numpy derivation, and the CLI.

use std::process::Command;

use serde_json::Value;
use zmpc_agent::{scenario, simulate};
use zmpc_client::Source;
use zmpc_control::SolveStatus;

fn reference() -> Value {
    serde_json::from_str(include_str!("../../tests/reference/paper_reference.json")).expect("reference JSON")
}

/// Every force, state, cost and solver status of both paper scenarios equals the numpy
/// transcription of Wang's algorithm with its own RK4, to 1e-9.
#[test]
fn paper_scenarios_match_the_numpy_closed_loop() {
    let expected = reference();
    for name in ["paper-unconstrained", "paper-constrained"] {
        let trajectory = simulate(&scenario::builtin(name).expect("built-in")).expect("runs");
        let rows = expected["trajectories"][name].as_array().expect("rows");
        assert_eq!(trajectory.samples.len(), rows.len(), "{name}");
        for (sample, row) in trajectory.samples.iter().zip(rows) {
            let close = |a: f64, b: &Value| {
                let b = b.as_f64().expect("number");
                (a - b).abs() <= 1e-9 * b.abs().max(1.0)
            };
            assert!(
                close(sample.u[0], &row["u"]),
                "{name} k={} u {:?} vs {}",
                sample.k,
                sample.u,
                row["u"]
            );
            assert!(close(sample.du[0], &row["du"]), "{name} k={} du", sample.k);
            assert!(
                close(sample.cost.expect("cost"), &row["cost"]),
                "{name} k={} cost",
                sample.k
            );
            for (i, value) in sample.state.iter().enumerate() {
                assert!(close(*value, &row["state"][i]), "{name} k={} state[{i}]", sample.k);
            }
            assert_eq!(
                sample.source.as_str(),
                row["status"].as_str().expect("status"),
                "{name} k={}",
                sample.k
            );
            assert_eq!(
                sample.iterations as u64,
                row["iterations"].as_u64().expect("iterations")
            );
        }
    }
}

/// The paper's constrained experiment (Figs. 6–7): Δu stays within ±10 up to Hildreth's
/// reported violation, the pendulum stays near upright and the cart settles at 1 m.
#[test]
fn paper_constrained_keeps_its_bounds_and_settles() {
    let trajectory = simulate(&scenario::builtin("paper-constrained").expect("built-in")).expect("runs");
    let mut constrained_steps = 0;
    for sample in &trajectory.samples {
        assert!(sample.violation < 5e-3, "k={} violation {}", sample.k, sample.violation);
        assert!(
            sample.du[0].abs() <= 10.0 + sample.violation + 1e-12,
            "k={} du {:?}",
            sample.k,
            sample.du
        );
        assert!(sample.state[2].abs() < 0.2, "k={} theta {}", sample.k, sample.state[2]);
        assert_ne!(sample.source, Source::Controller(SolveStatus::IterationLimit));
        constrained_steps += usize::from(sample.source == Source::Controller(SolveStatus::Optimal));
    }
    assert!(constrained_steps > 0, "the Δu bound is active at the step");
    for sample in &trajectory.samples[100..] {
        assert!(
            (sample.state[0] - 1.0).abs() < 1e-3,
            "k={} x {}",
            sample.k,
            sample.state[0]
        );
    }
    // Without the bound, the first move exceeds it: the constraint matters.
    let free = simulate(&scenario::builtin("paper-unconstrained").expect("built-in")).expect("runs");
    assert!(free.samples.iter().any(|sample| sample.du[0].abs() > 10.0));
}

/// The bounded scenario keeps θ within ±0.1 rad and the cart on its track, up to the
/// reported violation.
#[test]
fn paper_bounded_keeps_track_and_angle_limits() {
    let trajectory = simulate(&scenario::builtin("paper-bounded").expect("built-in")).expect("runs");
    for sample in &trajectory.samples {
        assert!(
            sample.state[2].abs() <= 0.1 + 0.01,
            "k={} theta {}",
            sample.k,
            sample.state[2]
        );
        assert!(
            (-0.31..=1.21).contains(&sample.state[0]),
            "k={} x {}",
            sample.k,
            sample.state[0]
        );
        assert!(sample.u[0].abs() <= 40.0 + sample.violation + 1e-12);
    }
    assert!((trajectory.samples.last().expect("samples").state[0] - 1.0).abs() < 1e-2);
}

#[test]
fn cli_writes_the_csv_and_the_figures() {
    let dir = std::env::temp_dir().join(format!("zmpc-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let scenario_file = dir.join("step.json");
    std::fs::write(
        &scenario_file,
        r#"{"session": {"constraints": {"du": [-10, 10]}}, "x0": [0, 0, 0, 0], "steps": 150, "substeps": 10,
            "reference": [[0.0, 0.0], [1.0, 1.0], [8.0, 0.0]]}"#,
    )
    .expect("scenario file");
    let csv = dir.join("traj.csv");
    let figures = dir.join("figures");
    let status = Command::new(env!("CARGO_BIN_EXE_zmpc-agent"))
        .args(["simulate", "--scenario"])
        .arg(&scenario_file)
        .arg("--out")
        .arg(&csv)
        .arg("--plot")
        .arg(&figures)
        .output()
        .expect("runs");
    assert!(status.status.success(), "{}", String::from_utf8_lossy(&status.stderr));
    let text = std::fs::read_to_string(&csv).expect("csv");
    let mut lines = text.lines();
    assert_eq!(
        lines.next(),
        Some("k,t,r,x,xdot,theta,thetadot,u,du,cost,status,iterations")
    );
    let rows: Vec<Vec<&str>> = lines.map(|line| line.split(',').collect()).collect();
    assert_eq!(rows.len(), 150);
    assert!(rows.iter().all(|row| row.len() == 12));
    // The reference steps up at t = 1 s and back at t = 8 s.
    assert_eq!(
        (rows[9][2], rows[10][2], rows[79][2], rows[80][2]),
        ("0", "1", "1", "0")
    );
    for figure in ["position.svg", "angle.svg", "force.svg", "cost.svg"] {
        let svg = std::fs::read_to_string(figures.join(figure)).expect("figure");
        assert!(svg.starts_with("<svg") && svg.contains("<polyline"), "{figure}");
    }

    let bad = Command::new(env!("CARGO_BIN_EXE_zmpc-agent"))
        .args(["simulate", "--scenario", "no-such-scenario", "--out"])
        .arg(dir.join("never.csv"))
        .output()
        .expect("runs");
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("no-such-scenario"));
    std::fs::remove_dir_all(&dir).expect("clean up");
}

/// The lab cart's scenarios: only x and θ measured, on 20 µm and 4096-count encoders
/// with noise of 0.1 mm and 1 mrad, and either a constant 1 N push from t = 3 s or a
/// pendulum 20 % heavier than the model. The cart settles at the set-point: its mean
/// error over the last 10 s is below 1 mm, and the pendulum stays up.
#[test]
fn an_estimating_session_is_offset_free_under_a_force_and_a_mass_error() {
    for name in ["lab-cart-force", "lab-cart-mass"] {
        let path = format!("{}/scenarios/{name}.json", env!("CARGO_MANIFEST_DIR"));
        let scenario = scenario::load(&path).expect("scenario");
        let trajectory = simulate(&scenario).expect("runs");
        let samples = &trajectory.samples;
        let last = &samples[samples.len() - 100..];
        let mean_error = last.iter().map(|sample| sample.state[0] - 1.0).sum::<f64>() / last.len() as f64;
        let wander = last
            .iter()
            .map(|sample| (sample.state[0] - 1.0).abs())
            .fold(0.0, f64::max);
        println!(
            "{name}: mean error {:.3} mm, largest {:.2} mm",
            mean_error * 1e3,
            wander * 1e3
        );
        assert!(mean_error.abs() < 1e-3, "{name}: mean error {mean_error}");
        assert!(wander < 0.02, "{name}: the cart wanders {wander} m");
        assert!(
            samples
                .iter()
                .all(|sample| sample.state[2].abs() < zmpc_control::FALL_ANGLE)
        );
        // The estimate follows the true state it never sees whole.
        for sample in last {
            let estimate = sample.state_estimate.as_ref().expect("estimated");
            assert!(
                (estimate[0] - sample.state[0]).abs() < 1e-3,
                "{name} k={}: {estimate:?}",
                sample.k
            );
            assert!(
                (estimate[2] - sample.state[2]).abs() < 5e-3,
                "{name} k={}: {estimate:?}",
                sample.k
            );
        }
    }
}

/// The CSV keeps the true states and adds the estimate's columns.
#[test]
fn the_csv_of_an_estimating_session_has_xhat_columns() {
    let path = format!("{}/scenarios/lab-cart-force.json", env!("CARGO_MANIFEST_DIR"));
    let mut scenario = scenario::load(&path).expect("scenario");
    scenario.steps = 5;
    let trajectory = simulate(&scenario).expect("runs");
    let mut csv = Vec::new();
    zmpc_agent::write_csv(&trajectory, &mut csv).expect("csv");
    let text = String::from_utf8(csv).expect("utf-8");
    assert_eq!(
        text.lines().next(),
        Some("k,t,r,x,xdot,theta,thetadot,xhat0,xhat1,xhat2,xhat3,u,du,cost,status,iterations")
    );
    assert_eq!(text.lines().nth(1).map(|line| line.split(',').count()), Some(16));
}

/// paper-bounded with a soft track end at 0.9 m that the 1 m step presses against:
/// never infeasible, and past the track end by no more than the plan's slack.
#[test]
fn paper_bounded_with_a_soft_track_limit_is_always_feasible() {
    let path = format!("{}/scenarios/paper-bounded-soft.json", env!("CARGO_MANIFEST_DIR"));
    let trajectory = simulate(&scenario::load(&path).expect("scenario")).expect("runs");
    for sample in &trajectory.samples {
        assert_ne!(
            sample.source,
            Source::Controller(SolveStatus::Infeasible),
            "k={}",
            sample.k
        );
        assert!(sample.state[2].abs() < zmpc_control::FALL_ANGLE);
        assert!(
            sample.u[0].abs() <= 40.0 && sample.du[0].abs() <= 10.0,
            "k={}",
            sample.k
        );
    }
    let largest = trajectory
        .samples
        .iter()
        .map(|sample| sample.state[0])
        .fold(f64::MIN, f64::max);
    assert!(
        largest < 1.0,
        "the cart holds near its soft track end, x reached {largest}"
    );
}

/// The swing-up's targets: up (|θ| < 0.05 rad) within 5 s, settled at x = 0 within 1 cm
/// by 6 s, |x| at most 2 cm over the soft 0.8 m, |F| ≤ 40 N.
fn assert_swung_up(name: &str, trajectory: &zmpc_agent::Trajectory) {
    let zmpc_agent::SwingUpFigures {
        up,
        settled,
        max_abs_x: max_x,
        max_abs_u: max_u,
    } = trajectory.swing_up();
    println!("{name}: up at {up:?} s, settled at {settled:?} s, max |x| {max_x:.4} m, max |F| {max_u:.3} N");
    assert!(up.is_some_and(|t| t <= 5.0), "{name}: up at {up:?}");
    assert!(settled.is_some_and(|t| t <= 6.0), "{name}: settled at {settled:?}");
    assert!(max_x <= 0.82, "{name}: |x| reached {max_x}");
    assert!(max_u <= 40.0, "{name}: |F| reached {max_u}");
}

/// `zmpc-agent simulate --scenario swing-up`, on the nominal plant and with the
/// pendulum 20 % heavier than the model: up (|θ| < 0.05 rad) within 5 s, settled at
/// x = 0 within 1 cm by 6 s, |x| at most 2 cm over the soft 0.8 m, |F| ≤ 40 N.
#[test]
fn the_swing_up_scenario_swings_up_and_settles() {
    let nominal = scenario::builtin("swing-up").expect("built-in");
    let params = zmpc_proto::CartPendulumParams::default();
    let heavier = zmpc_proto::Scenario {
        plant: Some(zmpc_proto::Plant::CartPendulum(zmpc_proto::CartPendulumParams {
            pendulum_mass: 1.2 * params.pendulum_mass,
            inertia: 1.2 * params.inertia,
            ..params
        })),
        ..nominal.clone()
    };
    for (name, scenario) in [("nominal", nominal), ("pendulum 20 % heavier", heavier)] {
        let trajectory = simulate(&scenario).expect("runs");
        assert_eq!(trajectory.samples[0].state[2], std::f64::consts::PI);
        assert_swung_up(name, &trajectory);
        assert!(
            trajectory
                .samples
                .iter()
                .all(|s| s.source == Source::Controller(SolveStatus::Optimal)
                    || s.source == Source::Controller(SolveStatus::Unconstrained)),
            "{name}: a QP did not end optimal"
        );
    }
}

/// The lab cart's swing-up (`scenarios/swing-up-encoders.json`): only x and θ measured,
/// on 20 µm and 4096-count encoders with noise of 0.1 mm and 1 mrad; the session's
/// extended Kalman filter estimates the rest, and the swing-up meets the built-in's
/// bounds, the estimate near the state it never sees whole.
#[test]
fn the_swing_up_from_the_encoders_alone_swings_up_and_settles() {
    let path = format!("{}/scenarios/swing-up-encoders.json", env!("CARGO_MANIFEST_DIR"));
    let trajectory = simulate(&scenario::load(&path).expect("scenario")).expect("runs");
    assert_swung_up("encoders", &trajectory);
    let worst_angle = trajectory
        .samples
        .iter()
        .map(|sample| (sample.state_estimate.as_ref().expect("estimated")[2] - sample.state[2]).abs())
        .fold(0.0, f64::max);
    println!("encoders: largest |θ̂ − θ| {worst_angle:.2e} rad");
    assert!(worst_angle < 0.02, "θ̂ off by {worst_angle} rad");
}

/// The one command of the README: the swing-up's figures without a CSV.
#[test]
fn cli_plots_the_swing_up_without_a_csv() {
    let dir = std::env::temp_dir().join(format!("zmpc-swing-up-{}", std::process::id()));
    let output = Command::new(env!("CARGO_BIN_EXE_zmpc-agent"))
        .args(["simulate", "--scenario", "swing-up", "--plot"])
        .arg(&dir)
        .output()
        .expect("runs");
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(stdout.contains("steps              160"), "{stdout}");
    let angle = std::fs::read_to_string(dir.join("angle.svg")).expect("angle figure");
    assert!(angle.contains("<polyline"));
    std::fs::remove_dir_all(&dir).expect("clean up");
}

/// The paper's constrained experiment with the cart written as equations
/// (`scenarios/models/cart-pendulum-paper.json`: the controller linearises the model,
/// the simulation integrates it) gives the built-in cart's forces and states to 1e-9.
#[test]
fn the_cart_written_as_a_model_runs_the_paper_experiment_as_the_built_in_cart() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/scenarios/models/cart-pendulum-paper.json");
    let modelled = simulate(&scenario::load(path).expect("loads")).expect("runs");
    let built_in = simulate(&scenario::builtin("paper-constrained").expect("built-in")).expect("runs");
    assert_eq!(modelled.samples.len(), built_in.samples.len());
    assert_eq!(modelled.state_names, ["x", "xdot", "theta", "thetadot"]);
    assert_same_run(&modelled, &built_in, 1e-9);
}

/// Asserts that two runs have the same inputs and states at every sample, to `tolerance`.
fn assert_same_run(a: &zmpc_agent::Trajectory, b: &zmpc_agent::Trajectory, tolerance: f64) {
    assert_eq!(a.samples.len(), b.samples.len());
    for (a, b) in a.samples.iter().zip(&b.samples) {
        for (u, v) in a.u.iter().zip(&b.u) {
            assert!((u - v).abs() <= tolerance, "k={}: u {:?} against {:?}", a.k, a.u, b.u);
        }
        for (x, y) in a.state.iter().zip(&b.state) {
            assert!(
                (x - y).abs() <= tolerance,
                "k={}: {:?} against {:?}",
                a.k,
                a.state,
                b.state
            );
        }
    }
}

/// The CSTR of do-mpc's example (Klatt and Engell; `scenarios/models/cstr.json`) under
/// nonlinear MPC on its model (`scenarios/models/cstr-setpoint.json`): c_b reaches its
/// set-point 0.6 mol/l with every bound on the concentrations, temperatures and inputs
/// held at every sample.
#[test]
fn the_cstr_reaches_its_set_point_within_every_bound() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/scenarios/models/cstr-setpoint.json");
    let scenario = scenario::load(path).expect("loads");
    let plant: zmpc_proto::Plant =
        serde_json::from_str(include_str!("../scenarios/models/cstr.json")).expect("the model file");
    assert_eq!(
        scenario.session.plant, plant,
        "the scenario's plant is the model file's"
    );
    let run = simulate(&scenario).expect("runs");
    assert_eq!(run.state_names, ["C_a", "C_b", "T_R", "T_K"]);
    let (bounds, inputs) = (
        [(0.1, 2.0), (0.1, 2.0), (50.0, 140.0), (50.0, 140.0)],
        [(5.0, 100.0), (-8500.0, 0.0)],
    );
    for sample in &run.samples {
        for (value, (min, max)) in sample.state.iter().zip(bounds) {
            assert!((min..=max).contains(value), "k={}: state {:?}", sample.k, sample.state);
        }
        for (value, (min, max)) in sample.u.iter().zip(inputs) {
            assert!((min..=max).contains(value), "k={}: inputs {:?}", sample.k, sample.u);
        }
    }
    let last = run.samples.last().expect("samples");
    let settled = run.samples.iter().filter(|sample| sample.k >= 50);
    let worst = settled.map(|sample| (sample.state[1] - 0.6).abs()).fold(0.0, f64::max);
    println!(
        "c_b {} at the end, within {worst:.1e} of 0.6 from sample 50",
        last.state[1]
    );
    assert!(worst < 0.005, "c_b left 0.6 by {worst}");
}

/// `plant_parameters` changes the simulated model's parameters only: the paper's
/// experiment with the cart model's pendulum 10 % heavier in the plant alone runs as the
/// built-in cart's with the heavier pendulum in its `plant`, to 1e-9; a parameter the
/// model does not have, or a plant without parameters, is refused by name.
#[test]
fn plant_parameters_change_the_simulated_model_alone() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/scenarios/models/cart-pendulum-paper.json");
    let mut modelled = scenario::load(path).expect("loads");
    modelled.plant_parameters = Some(serde_json::from_str(r#"{"m": 0.396}"#).expect("parameters"));
    let mut built_in = scenario::builtin("paper-constrained").expect("built-in");
    built_in.plant = Some(serde_json::from_str(r#"{"cart_pendulum": {"pendulum_mass": 0.396}}"#).expect("plant"));
    let (a, b) = (simulate(&modelled).expect("runs"), simulate(&built_in).expect("runs"));
    let nominal = simulate(&scenario::load(path).expect("loads")).expect("runs");
    let mut moved = 0.0_f64;
    assert_same_run(&a, &b, 1e-9);
    for (a, nominal) in a.samples.iter().zip(&nominal.samples) {
        moved = moved.max((a.u[0] - nominal.u[0]).abs());
    }
    assert!(moved > 1e-3, "the heavier plant changed nothing: {moved}");

    let field = |scenario: &zmpc_proto::Scenario| match scenario::validate(scenario) {
        Err(scenario::ScenarioError::Field { field, .. }) => field,
        other => panic!("{other:?}"),
    };
    modelled.plant_parameters = Some(serde_json::from_str(r#"{"mass": 1}"#).expect("parameters"));
    assert_eq!(field(&modelled), "plant_parameters.mass");
    built_in.plant_parameters = Some(serde_json::from_str(r#"{"m": 1}"#).expect("parameters"));
    assert_eq!(field(&built_in), "plant_parameters");
}
