//! The model language end to end: values and Jacobians against independent
//! evaluations (hand-written formulas, dual numbers over random expression trees), the
//! refusals with their fields and columns, and arbitrary input that never panics.

use proptest::prelude::*;
use zmpc_model::{Limits, Model, ModelError, ModelSource};

const LIMITS: Limits = Limits {
    max_states: 32,
    max_inputs: 8,
    max_parameters: 64,
    max_expression_nodes: 20_000,
    max_expression_bytes: 64 * 1024,
    max_graph_nodes: 200_000,
};

fn names(list: &[&str]) -> Vec<String> {
    list.iter().map(|name| name.to_string()).collect()
}

fn pairs(list: &[(&str, &str)]) -> Vec<(String, String)> {
    list.iter().map(|(a, b)| (a.to_string(), b.to_string())).collect()
}

struct Source {
    states: Vec<String>,
    inputs: Vec<String>,
    parameters: Vec<(String, f64)>,
    definitions: Vec<(String, String)>,
    ode: Vec<(String, String)>,
    expressions: Vec<(String, String)>,
}

impl Source {
    fn compile(&self) -> Result<Model, ModelError> {
        Model::compile(
            &ModelSource {
                states: &self.states,
                inputs: &self.inputs,
                parameters: &self.parameters,
                definitions: &self.definitions,
                ode: &self.ode,
                expressions: &self.expressions,
            },
            &LIMITS,
        )
    }
}

/// A cart with a pendulum written as the example: definitions in an order
/// other than their use.
fn cart() -> Source {
    Source {
        states: names(&["x", "v", "theta", "omega"]),
        inputs: names(&["F"]),
        parameters: vec![
            ("M".into(), 2.4),
            ("m".into(), 0.23),
            ("l".into(), 0.36),
            ("g".into(), 9.81),
        ],
        definitions: pairs(&[("den", "M + m*s^2"), ("s", "sin(theta)"), ("c", "cos(theta)")]),
        ode: pairs(&[
            ("omega", "((M + m)*g*s - c*(F + m*l*omega^2*s))/(l*den)"),
            ("x", "v"),
            ("v", "(F + m*l*omega^2*s - m*g*s*c)/den"),
            ("theta", "omega"),
        ]),
        expressions: pairs(&[("path[0].expr", "x + l*sin(theta)")]),
    }
}

/// The same cart's dynamics written by hand.
fn cart_by_hand(state: &[f64], force: f64) -> [f64; 4] {
    let (m_cart, m, l, g) = (2.4, 0.23, 0.36, 9.81);
    let (s, c) = (state[2].sin(), state[2].cos());
    let den = m_cart + m * s * s;
    let omega = state[3];
    [
        state[1],
        (force + m * l * omega * omega * s - m * g * s * c) / den,
        omega,
        ((m_cart + m) * g * s - c * (force + m * l * omega * omega * s)) / (l * den),
    ]
}

#[test]
fn the_cart_written_as_equations_is_the_cart_written_by_hand() {
    let model = cart().compile().expect("compiles");
    assert_eq!(model.state_names(), names(&["x", "v", "theta", "omega"]).as_slice());
    let mut workspace = model.workspace();
    let (mut f, mut f_x, mut f_u) = ([0.0; 4], [0.0; 16], [0.0; 4]);
    for (state, force) in [
        ([0.0, 0.0, 0.0, 0.0], 0.0),
        ([0.3, -1.2, 2.9, 4.1], 17.0),
        ([-0.7, 0.4, -1.1, -6.0], -40.0),
    ] {
        let expected = cart_by_hand(&state, force);
        model.derivative(&mut workspace, &state, &[force], &mut f);
        for i in 0..4 {
            assert!(
                (f[i] - expected[i]).abs() <= 1e-14 * expected[i].abs().max(1.0),
                "{f:?} {expected:?}"
            );
        }
        model.derivative_and_jacobian(&mut workspace, &state, &[force], &mut f, &mut f_x, &mut f_u);
        for i in 0..4 {
            assert!((f[i] - expected[i]).abs() <= 1e-14 * expected[i].abs().max(1.0));
        }
        // Against central differences of the hand-written dynamics.
        for j in 0..5 {
            let step = 1e-6;
            let shifted = |t: f64| {
                let mut s = state;
                let mut u = force;
                if j < 4 {
                    s[j] += t;
                } else {
                    u += t;
                }
                cart_by_hand(&s, u)
            };
            let (plus, minus) = (shifted(step), shifted(-step));
            for i in 0..4 {
                let difference = (plus[i] - minus[i]) / (2.0 * step);
                let exact = if j < 4 { f_x[i * 4 + j] } else { f_u[i] };
                assert!(
                    (difference - exact).abs() <= 1e-6 * exact.abs().max(1.0),
                    "∂f_{i}/∂{j}: {exact} against {difference}"
                );
            }
        }
        let (mut h, mut h_x, mut h_u) = ([0.0], [0.0; 4], [0.0]);
        model.expressions_and_jacobian(&mut workspace, &state, &[force], &mut h, &mut h_x, &mut h_u);
        assert!((h[0] - (state[0] + 0.36 * state[2].sin())).abs() < 1e-15);
        assert_eq!(h_x, [1.0, 0.0, 0.36 * state[2].cos(), 0.0]);
        assert_eq!(h_u, [0.0]);
    }
    assert!(!model.expression_uses_inputs(0));
    let sizes = model.sizes();
    assert!(
        sizes.jacobian_instructions < 3 * sizes.dynamics_instructions + 60,
        "{sizes:?}"
    );
}

#[test]
fn an_expression_depends_on_the_inputs_unless_its_input_derivatives_vanish() {
    let mut source = cart();
    source.expressions = pairs(&[
        ("path[0].expr", "x + l*sin(theta)"),
        ("path[1].expr", "F*v"),
        ("path[2].expr", "x + 0*F + (F - F)"),
        ("path[3].expr", "den"),
        ("path[4].expr", "omega^2 + F^2"),
    ]);
    let model = source.compile().expect("compiles");
    let uses: Vec<bool> = (0..5).map(|i| model.expression_uses_inputs(i)).collect();
    assert_eq!(uses, [false, true, false, false, true]);
}

#[test]
fn parameters_change_without_recompiling() {
    let model = cart().compile().expect("compiles");
    let mut workspace = model.workspace();
    let state = [0.0, 0.0, 0.2, 0.0];
    let mut before = [0.0; 4];
    model.derivative(&mut workspace, &state, &[0.0], &mut before);
    model.set_parameters(&mut workspace, &[2.4, 0.23, 0.36, 2.0 * 9.81]);
    let mut after = [0.0; 4];
    model.derivative(&mut workspace, &state, &[0.0], &mut after);
    assert!((after[3] - 2.0 * before[3]).abs() < 1e-12, "{before:?} {after:?}");
}

fn refusal(edit: impl FnOnce(&mut Source)) -> ModelError {
    let mut source = cart();
    edit(&mut source);
    source.compile().expect_err("refused")
}

#[test]
fn refusals_name_the_field_and_the_column() {
    let cases: Vec<(ModelError, &str, Option<usize>, &str)> = vec![
        (
            refusal(|s| s.ode[1].1 = "v + q".into()),
            "ode.x",
            Some(5),
            "unknown name `q`",
        ),
        (
            refusal(|s| s.ode[1].1 = "v + foo(v)".into()),
            "ode.x",
            Some(5),
            "unknown function `foo`",
        ),
        (
            refusal(|s| s.definitions[0].1 = "M + m*s^^2".into()),
            "definitions.den",
            Some(9),
            "expected a number",
        ),
        (
            refusal(|s| {
                s.ode.pop();
            }),
            "ode",
            None,
            "no equation for the state `theta`",
        ),
        (
            refusal(|s| s.ode.push(("q".into(), "1".into()))),
            "ode.q",
            None,
            "`q` is not a state",
        ),
        (
            refusal(|s| s.ode.push(("F".into(), "1".into()))),
            "ode.F",
            None,
            "`F` is not a state",
        ),
        (
            refusal(|s| s.ode.push(("x".into(), "1".into()))),
            "ode.x",
            None,
            "given twice",
        ),
        (
            refusal(|s| s.parameters.push(("x".into(), 1.0))),
            "parameters.x",
            None,
            "used twice",
        ),
        (
            refusal(|s| s.definitions.push(("F".into(), "1".into()))),
            "definitions.F",
            None,
            "used twice",
        ),
        (
            refusal(|s| s.states[0] = "sin".into()),
            "states[0]",
            None,
            "name of a function",
        ),
        (refusal(|s| s.inputs[0] = "2F".into()), "inputs[0]", None, "not a name"),
        (
            refusal(|s| s.parameters[0].1 = f64::INFINITY),
            "parameters.M",
            None,
            "finite",
        ),
        (refusal(|s| s.inputs.clear()), "inputs", None, "between 1 and 8"),
        (
            refusal(|s| {
                s.definitions = pairs(&[("s", "sin(theta) + c"), ("c", "cos(theta) + den"), ("den", "M + m*s^2")]);
            }),
            "definitions.s",
            None,
            "cycle: s → c → den → s",
        ),
        (
            refusal(|s| s.definitions.push(("me".into(), "me + 1".into()))),
            "definitions.me",
            None,
            "cycle: me → me",
        ),
        (
            refusal(|s| s.expressions[0].1 = "x +".into()),
            "path[0].expr",
            Some(4),
            "expected a number",
        ),
    ];
    for (error, field, column, reason) in cases {
        assert_eq!(error.field(), field, "{error}");
        assert_eq!(error.column(), column, "{error}");
        assert!(error.to_string().contains(reason), "{error} should say {reason}");
    }
}

#[test]
fn limits_bound_the_model_and_its_derivatives() {
    let many: Vec<String> = (0..33).map(|i| format!("x{i}")).collect();
    let source = Source {
        states: many.clone(),
        inputs: names(&["u"]),
        parameters: vec![],
        definitions: vec![],
        ode: many.iter().map(|x| (x.clone(), "u".to_string())).collect(),
        expressions: vec![],
    };
    assert_eq!(source.compile().expect_err("too many").field(), "states");
    // A sum of 20 001 terms is over the node budget (and is parsed without recursion).
    let long = vec!["x"; 10_001].join(" + ");
    let mut source = cart();
    source.ode[1].1 = long;
    let error = source.compile().expect_err("over budget");
    assert!(error.to_string().contains("more expression nodes"), "{error}");
    // Nested products of sines whose derivatives do not share: bounded by the graph.
    let mut nested = "x".to_string();
    for i in 0..12 {
        nested = format!("sin({nested} * v{i})");
    }
    let states: Vec<String> = std::iter::once("x".to_string())
        .chain((0..12).map(|i| format!("v{i}")))
        .collect();
    let source = Source {
        ode: states.iter().map(|state| (state.clone(), nested.clone())).collect(),
        states,
        inputs: names(&["u"]),
        parameters: vec![],
        definitions: vec![],
        expressions: vec![],
    };
    let compiled = Model::compile(
        &ModelSource {
            states: &source.states,
            inputs: &source.inputs,
            parameters: &source.parameters,
            definitions: &source.definitions,
            ode: &source.ode,
            expressions: &source.expressions,
        },
        &Limits {
            max_graph_nodes: 100,
            ..LIMITS
        },
    );
    let error = compiled.expect_err("graph too large");
    assert!(error.to_string().contains("more than 100 graph nodes"), "{error}");
    let mut source = cart();
    source.ode[1].1 = "x".repeat(LIMITS.max_expression_bytes + 1);
    assert!(
        source
            .compile()
            .expect_err("too long")
            .to_string()
            .contains("longer than")
    );
}

#[test]
fn a_value_or_derivative_that_is_not_finite_is_refused_by_name() {
    let mut source = cart();
    source.ode[1].1 = "log(v)".into();
    let model = source.compile().expect("compiles");
    let error = model
        .check_finite_at(&[0.0; 4], &[0.0], "the test point")
        .expect_err("log 0");
    assert_eq!(error.field(), "ode.x");
    assert!(
        model
            .check_finite_at(&[0.0, 1.0, 0.0, 0.0], &[0.0], "the test point")
            .is_ok()
    );
    let mut source = cart();
    source.ode[1].1 = "sqrt(v)".into();
    let model = source.compile().expect("compiles");
    let error = model
        .check_finite_at(&[0.0; 4], &[0.0], "the test point")
        .expect_err("d sqrt at 0");
    assert!(error.to_string().contains("derivative in `v`"), "{error}");
}

#[test]
fn powers_follow_mathematics() {
    for (text, value) in [
        ("-x^2", -9.0),
        ("2^3^2", 512.0),
        ("x**2", 9.0),
        ("x^-1", 1.0 / 3.0),
        ("x^0.5", 3f64.sqrt()),
    ] {
        let source = Source {
            states: names(&["x"]),
            inputs: names(&["u"]),
            parameters: vec![],
            definitions: vec![],
            ode: pairs(&[("x", text)]),
            expressions: vec![],
        };
        let model = source.compile().expect("compiles");
        let mut f = [0.0];
        model.derivative(&mut model.workspace(), &[3.0], &[0.0], &mut f);
        assert!((f[0] - value).abs() < 1e-15, "{text}: {}", f[0]);
    }
}

/// A value with its derivatives in the variables: the independent forward mode. Each
/// carries the magnitude of the terms it was summed from (the same recursion on
/// absolute values), so that a comparison can tell rounding in a cancellation, which
/// two correct evaluations in another order may differ by, from a wrong derivative.
#[derive(Debug, Clone)]
struct Dual {
    value: f64,
    d: Vec<f64>,
    /// The magnitude of the terms of `value`.
    magnitude: f64,
    /// The magnitude of the terms of each of `d`.
    scale: Vec<f64>,
}

impl Dual {
    fn variable(value: f64, index: usize) -> Self {
        let d: Vec<f64> = (0..3).map(|j| if j == index { 1.0 } else { 0.0 }).collect();
        Self {
            value,
            magnitude: value.abs(),
            scale: d.clone(),
            d,
        }
    }

    fn number(value: f64) -> Self {
        Self {
            value,
            d: vec![0.0; 3],
            magnitude: value.abs(),
            scale: vec![0.0; 3],
        }
    }

    fn map(&self, value: f64, factor: f64) -> Self {
        Self {
            value,
            d: self.d.iter().map(|d| d * factor).collect(),
            magnitude: value.abs().max(factor.abs() * self.magnitude),
            scale: self.scale.iter().map(|s| s * factor.abs()).collect(),
        }
    }

    fn combine(&self, other: &Self, value: f64, a: f64, b: f64) -> Self {
        Self {
            value,
            d: self.d.iter().zip(&other.d).map(|(x, y)| a * x + b * y).collect(),
            magnitude: value.abs().max(a.abs() * self.magnitude + b.abs() * other.magnitude),
            scale: self
                .scale
                .iter()
                .zip(&other.scale)
                .map(|(x, y)| a.abs() * x + b.abs() * y)
                .collect(),
        }
    }
}

/// A random expression tree over the variables x0, x1, u0.
#[derive(Debug, Clone)]
enum Tree {
    Variable(usize),
    Number(f64),
    Negate(Box<Tree>),
    Binary(char, Box<Tree>, Box<Tree>),
    Call(&'static str, Box<Tree>),
    Square(Box<Tree>),
}

const VARIABLES: [&str; 3] = ["x0", "x1", "u0"];

impl Tree {
    fn text(&self) -> String {
        match self {
            Tree::Variable(i) => VARIABLES[*i].to_string(),
            Tree::Number(value) => format!("{value:?}"),
            Tree::Negate(a) => format!("-({})", a.text()),
            Tree::Binary(op, a, b) => format!("({}) {op} ({})", a.text(), b.text()),
            Tree::Call(name, a) => format!("{name}({})", a.text()),
            Tree::Square(a) => format!("({})^2", a.text()),
        }
    }

    fn dual(&self, at: &[f64; 3]) -> Dual {
        match self {
            Tree::Variable(i) => Dual::variable(at[*i], *i),
            Tree::Number(value) => Dual::number(*value),
            Tree::Negate(a) => {
                let a = a.dual(at);
                a.map(-a.value, -1.0)
            }
            Tree::Square(a) => {
                let a = a.dual(at);
                a.map(a.value * a.value, 2.0 * a.value)
            }
            Tree::Binary(op, a, b) => {
                let (a, b) = (a.dual(at), b.dual(at));
                match op {
                    '+' => a.combine(&b, a.value + b.value, 1.0, 1.0),
                    '-' => a.combine(&b, a.value - b.value, 1.0, -1.0),
                    '*' => a.combine(&b, a.value * b.value, b.value, a.value),
                    _ => a.combine(&b, a.value / b.value, 1.0 / b.value, -a.value / (b.value * b.value)),
                }
            }
            Tree::Call(name, a) => {
                let a = a.dual(at);
                let x = a.value;
                match *name {
                    "sin" => a.map(x.sin(), x.cos()),
                    "cos" => a.map(x.cos(), -x.sin()),
                    "tanh" => a.map(x.tanh(), 1.0 - x.tanh().powi(2)),
                    "atan" => a.map(x.atan(), 1.0 / (1.0 + x * x)),
                    "exp" => a.map(x.exp(), x.exp()),
                    "sinh" => a.map(x.sinh(), x.cosh()),
                    _ => unreachable!("only the functions generated"),
                }
            }
        }
    }
}

fn tree() -> impl Strategy<Value = Tree> {
    let leaf = prop_oneof![
        (0..3_usize).prop_map(Tree::Variable),
        (-3.0..3.0_f64).prop_map(Tree::Number),
    ];
    leaf.prop_recursive(6, 48, 2, |inner| {
        prop_oneof![
            inner.clone().prop_map(|a| Tree::Negate(Box::new(a))),
            inner.clone().prop_map(|a| Tree::Square(Box::new(a))),
            (
                prop::sample::select(vec!['+', '-', '*', '/']),
                inner.clone(),
                inner.clone()
            )
                .prop_map(|(op, a, b)| Tree::Binary(op, Box::new(a), Box::new(b))),
            (
                prop::sample::select(vec!["sin", "cos", "tanh", "atan", "exp", "sinh"]),
                inner
            )
                .prop_map(|(name, a)| Tree::Call(name, Box::new(a))),
        ]
    })
}

fn cases(default: u32) -> u32 {
    std::env::var("PROPTEST_CASES")
        .ok()
        .and_then(|value| value.parse().ok())
        .unwrap_or(default)
}

/// Within 1e-9 relative to the magnitude of the terms `b` was summed from.
fn close(a: f64, b: f64, magnitude: f64) -> bool {
    a == b || (a - b).abs() <= 1e-9 * magnitude.max(a.abs()).max(b.abs()).max(1.0)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(cases(500)))]

    /// The tape's value and Jacobian of a random expression equal an independent
    /// dual-number evaluation of the same tree.
    #[test]
    fn values_and_jacobians_match_dual_numbers(
        first in tree(),
        second in tree(),
        at in prop::array::uniform3(-2.0..2.0_f64),
    ) {
        let source = Source {
            states: names(&["x0", "x1"]),
            inputs: names(&["u0"]),
            parameters: vec![],
            definitions: pairs(&[("shared", &first.text())]),
            ode: vec![("x0".into(), "shared".into()), ("x1".into(), format!("shared * ({})", second.text()))],
            expressions: vec![],
        };
        let model = source.compile().expect("a generated tree compiles");
        let (a, b) = (first.dual(&at), second.dual(&at));
        let expected = [a.clone(), a.combine(&b, a.value * b.value, b.value, a.value)];
        prop_assume!(expected.iter().all(|dual| dual.value.is_finite() && dual.d.iter().all(|d| d.is_finite() && d.abs() < 1e12)));
        let mut workspace = model.workspace();
        let (mut f, mut f_x, mut f_u) = ([0.0; 2], [0.0; 4], [0.0; 2]);
        model.derivative_and_jacobian(&mut workspace, &at[..2], &at[2..], &mut f, &mut f_x, &mut f_u);
        for (i, dual) in expected.iter().enumerate() {
            prop_assert!(close(f[i], dual.value, dual.magnitude), "f_{i} of {:?}: {} against {}", source.ode, f[i], dual.value);
            for j in 0..2 {
                prop_assert!(close(f_x[i * 2 + j], dual.d[j], dual.scale[j]), "∂f_{i}/∂x_{j}: {} against {}", f_x[i * 2 + j], dual.d[j]);
            }
            prop_assert!(close(f_u[i], dual.d[2], dual.scale[2]), "∂f_{i}/∂u: {} against {}", f_u[i], dual.d[2]);
        }
        let mut alone = [0.0; 2];
        model.derivative(&mut workspace, &at[..2], &at[2..], &mut alone);
        prop_assert_eq!(alone, f);
    }

    /// Any text as an equation is compiled or refused with a field, never a panic.
    #[test]
    fn arbitrary_text_never_panics(text in "[-+*/^(),.0-9eExuvsinco_a-z ]{0,80}") {
        let mut source = cart();
        source.ode[1].1 = text;
        if let Err(error) = source.compile() {
            prop_assert!(!error.field().is_empty());
        }
    }

    /// Any unicode never panics either, and a parse error's column is within the text.
    #[test]
    fn arbitrary_unicode_never_panics(text in "\\PC{0,40}") {
        let mut source = cart();
        source.ode[1].1 = text.clone();
        if let Err(ModelError::Expression { column, .. }) = source.compile() {
            prop_assert!(column >= 1 && column <= text.chars().count() + 1);
        }
    }
}
