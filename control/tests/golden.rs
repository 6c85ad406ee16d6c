//! Single-input, single-output sessions compute their recorded numbers bit for bit:
//! closed loops and SessionInfo recorded from the controller (files under `golden/`: the
//! trajectory CSVs of `zmpc-agent simulate` and the SessionInfo a server returned) are
//! reproduced exactly, every f64 to the bit. A change to these files is a deliberate
//! change of the numbers, and its commit says why.

use zmpc_control::{Controller, Reference, ReferenceSchedule, SimulatedPlant};
use zmpc_proto::{Constraints, Scenario, SessionConfig, decode_json};

const GOLDEN: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/golden");

fn read(name: &str) -> String {
    std::fs::read_to_string(format!("{GOLDEN}/{name}")).unwrap_or_else(|error| panic!("{name}: {error}"))
}

/// The paper's built-in scenarios as `zmpc-agent` defines them: a 1 m step at t = 1 s.
fn builtin(constraints: Constraints) -> Scenario {
    Scenario {
        session: SessionConfig {
            constraints,
            ..SessionConfig::default()
        },
        ..Scenario::default()
    }
}

fn scenarios() -> Vec<(&'static str, Scenario)> {
    let file = |name: &str| decode_json(read(&format!("{name}.json")).as_bytes(), usize::MAX).expect("scenario");
    vec![
        ("paper-unconstrained", builtin(Constraints::default())),
        ("paper-constrained", builtin(Constraints::paper())),
        ("paper-bounded", builtin(Constraints::paper_bounded())),
        ("paper-bounded-active-set", file("paper-bounded-active-set")),
        ("paper-preview", file("paper-preview")),
        ("state-space", file("state-space")),
    ]
}

/// The closed loop of `zmpc-agent simulate`, written as its CSV rows are.
fn simulate(scenario: &Scenario) -> Vec<String> {
    let config = &scenario.session;
    let mut controller = Controller::new(config).expect("valid");
    let plant = SimulatedPlant::new(&config.plant).expect("valid");
    let schedule = ReferenceSchedule::new(&scenario.reference, config.ts, 1);
    let mut state = scenario.x0.clone().unwrap_or_else(|| vec![0.0; plant.n_states()]);
    let mut preview = vec![0.0; config.np];
    let mut rows = Vec::new();
    for k in 0..scenario.steps {
        let t = k as f64 * config.ts;
        let r = schedule.value_at(t)[0];
        for (i, value) in preview.iter_mut().enumerate() {
            *value = schedule.value_at((k + i + 1) as f64 * config.ts)[0];
        }
        let reference = if scenario.preview {
            Reference::Preview(&preview)
        } else {
            Reference::SetPoint(r)
        };
        let output = controller.step(&state, reference, None).expect("step");
        let states: Vec<String> = state.iter().map(f64::to_string).collect();
        rows.push(format!(
            "{k},{t},{r},{},{},{},{},{},{}",
            states.join(","),
            output.u[0],
            output.delta_u[0],
            output.cost,
            output.status,
            output.iterations
        ));
        let u = output.u.to_vec();
        plant.advance(&mut state, &u, config.ts, scenario.substeps);
    }
    rows
}

#[test]
fn closed_loops_are_reproduced_to_the_bit() {
    for (name, scenario) in scenarios() {
        let golden = read(&format!("{name}.csv"));
        let rows = simulate(&scenario);
        let expected: Vec<&str> = golden.lines().skip(1).collect();
        assert_eq!(rows.len(), expected.len(), "{name}: rows");
        for (k, (row, expected)) in rows.iter().zip(expected).enumerate() {
            assert_eq!(row, expected, "{name}: sample {k}");
        }
    }
}

#[test]
fn session_infos_are_reproduced_to_the_bit() {
    let scenario = |name: &str| -> SessionConfig {
        decode_json::<Scenario>(read(&format!("{name}.json")).as_bytes(), usize::MAX)
            .expect("scenario")
            .session
    };
    for (name, config) in [
        ("paper", SessionConfig::default()),
        ("paper-bounded-active-set", scenario("paper-bounded-active-set")),
        ("paper-preview", scenario("paper-preview")),
        ("state-space", scenario("state-space")),
    ] {
        let info = Controller::new(&config).expect("valid").info("g");
        let encoded = serde_json::to_string(&info).expect("encodes");
        assert_eq!(encoded, read(&format!("{name}.info.json")), "{name}");
    }
}
