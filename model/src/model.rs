//! A model compiled from its source: names checked, expressions parsed and resolved,
//! definitions ordered, the graph built and differentiated, and the tapes made.
//!
//! The tapes' variables are v = [x; u; p]: the states, the inputs, then the parameters.
//! The dynamics' tape computes f(x, u; p) alone; the Jacobian's computes f, then
//! ∂f/∂x (nx × nx, by rows), then ∂f/∂u (nx × nu, by rows). The further expressions
//! (a session's path constraints h(x, u)) have a tape of the same two kinds.

use std::collections::HashMap;

use crate::error::ModelError;
use crate::graph::{Binary, Full, Graph, NodeId, Unary};
use crate::parse::{Ast, Function, Parsed, parse};
use crate::tape::Tape;

/// What a model may hold, so that one model cannot exhaust the host.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Most states nx.
    pub max_states: usize,
    /// Most inputs nu.
    pub max_inputs: usize,
    /// Most parameters.
    pub max_parameters: usize,
    /// Most parsed expression nodes, over every expression of the model.
    pub max_expression_nodes: usize,
    /// Longest expression, in bytes.
    pub max_expression_bytes: usize,
    /// Most nodes of the graph with every derivative (memory and config time).
    pub max_graph_nodes: usize,
}

/// A model as written: names and expressions, each expression with the field that
/// names it in errors.
#[derive(Debug, Clone, Copy)]
pub struct ModelSource<'a> {
    /// The states, in order.
    pub states: &'a [String],
    /// The inputs, in order.
    pub inputs: &'a [String],
    /// The parameters with their values, in order.
    pub parameters: &'a [(String, f64)],
    /// Named intermediate values, in any order.
    pub definitions: &'a [(String, String)],
    /// dx/dt of each state, by the state's name, in any order.
    pub ode: &'a [(String, String)],
    /// Further expressions of the states, inputs, parameters and definitions (a
    /// session's path constraints), each with its field.
    pub expressions: &'a [(String, String)],
}

/// How large a compiled model is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ModelSizes {
    /// Parsed expression nodes.
    pub expression_nodes: usize,
    /// Nodes of the graph with every derivative, shared subexpressions counted once.
    pub graph_nodes: usize,
    /// Instructions of the dynamics' tape (f alone).
    pub dynamics_instructions: usize,
    /// Instructions of the Jacobian's tape (f and its Jacobians together).
    pub jacobian_instructions: usize,
}

/// A compiled model. Immutable: each user of it evaluates into a [`Workspace`] of
/// its own.
#[derive(Debug, Clone, PartialEq)]
pub struct Model {
    states: Vec<String>,
    inputs: Vec<String>,
    parameter_names: Vec<String>,
    parameters: Vec<f64>,
    expression_fields: Vec<String>,
    /// Whether each expression's derivative in some input is not identically zero.
    expression_inputs: Vec<bool>,
    dynamics: Tape,
    dynamics_jacobian: Tape,
    expressions: Tape,
    expressions_jacobian: Tape,
    sizes: ModelSizes,
}

/// The work arrays of one user of a [`Model`], with its parameter values. Evaluating
/// into it allocates nothing.
#[derive(Debug, Clone, PartialEq)]
pub struct Workspace {
    dynamics: Vec<f64>,
    dynamics_jacobian: Vec<f64>,
    expressions: Vec<f64>,
    expressions_jacobian: Vec<f64>,
    /// The outputs of the last tape run.
    outputs: Vec<f64>,
}

fn is_identifier(name: &str) -> bool {
    let mut characters = name.chars();
    characters
        .next()
        .is_some_and(|first| first.is_ascii_alphabetic() || first == '_')
        && characters.all(|c| c.is_ascii_alphanumeric() || c == '_')
}

/// What a name stands for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Meaning {
    /// Variable i of the tapes.
    Variable(u32),
    /// Definition i.
    Definition(usize),
}

impl Model {
    /// Compiles `source` within `limits`.
    pub fn compile(source: &ModelSource<'_>, limits: &Limits) -> Result<Self, ModelError> {
        let (nx, nu, np) = (source.states.len(), source.inputs.len(), source.parameters.len());
        for (field, count, max, least) in [
            ("states", nx, limits.max_states, 1),
            ("inputs", nu, limits.max_inputs, 1),
            ("parameters", np, limits.max_parameters, 0),
        ] {
            if count < least || count > max {
                return Err(ModelError::model(
                    field,
                    format!("must name between {least} and {max}, got {count}"),
                ));
            }
        }
        let mut meanings: HashMap<&str, Meaning> = HashMap::new();
        let names = source
            .states
            .iter()
            .enumerate()
            .map(|(i, name)| (format!("states[{i}]"), name.as_str()))
            .chain(
                source
                    .inputs
                    .iter()
                    .enumerate()
                    .map(|(i, name)| (format!("inputs[{i}]"), name.as_str())),
            )
            .chain(
                source
                    .parameters
                    .iter()
                    .map(|(name, _)| (format!("parameters.{name}"), name.as_str())),
            );
        for (index, (field, name)) in names.enumerate() {
            check_name(&field, name, &meanings)?;
            meanings.insert(name, Meaning::Variable(index as u32));
        }
        for (name, value) in source.parameters {
            if !value.is_finite() {
                return Err(ModelError::model(
                    format!("parameters.{name}"),
                    "must be a finite number",
                ));
            }
        }
        for (index, (name, _)) in source.definitions.iter().enumerate() {
            check_name(&format!("definitions.{name}"), name, &meanings)?;
            meanings.insert(name, Meaning::Definition(index));
        }
        let mut ode: Vec<Option<&str>> = vec![None; nx];
        for (state, text) in source.ode {
            let field = format!("ode.{state}");
            match meanings.get(state.as_str()) {
                Some(Meaning::Variable(index)) if (*index as usize) < nx => {
                    let slot = &mut ode[*index as usize];
                    if slot.is_some() {
                        return Err(ModelError::model(field, "is given twice"));
                    }
                    *slot = Some(text);
                }
                _ => return Err(ModelError::model(field, format!("`{state}` is not a state"))),
            }
        }
        if let Some(missing) = ode.iter().position(Option::is_none) {
            return Err(ModelError::model(
                "ode",
                format!("has no equation for the state `{}`", source.states[missing]),
            ));
        }

        // Parse everything against one node budget.
        let mut budget = limits.max_expression_nodes;
        let mut parse_field = |field: String, text: &str| {
            if text.len() > limits.max_expression_bytes {
                return Err(ModelError::model(
                    field,
                    format!("is longer than {} bytes", limits.max_expression_bytes),
                ));
            }
            let parsed = parse(&field, text, &mut budget)?;
            for (name, column) in parsed.names() {
                if !meanings.contains_key(name) {
                    return Err(ModelError::parse(&field, column, format!("unknown name `{name}`")));
                }
            }
            Ok((field, parsed))
        };
        let definitions: Vec<(String, Parsed)> = source
            .definitions
            .iter()
            .map(|(name, text)| parse_field(format!("definitions.{name}"), text))
            .collect::<Result<_, _>>()?;
        let equations: Vec<(String, Parsed)> = ode
            .iter()
            .zip(source.states)
            .map(|(text, state)| parse_field(format!("ode.{state}"), text.unwrap_or_default()))
            .collect::<Result<_, _>>()?;
        let expressions: Vec<(String, Parsed)> = source
            .expressions
            .iter()
            .map(|(field, text)| parse_field(field.clone(), text))
            .collect::<Result<_, _>>()?;
        let expression_nodes = limits.max_expression_nodes - budget;

        let order = definition_order(&definitions, &meanings)?;
        let full = |_: Full| {
            ModelError::model(
                "ode",
                format!(
                    "the model and its derivatives need more than {} graph nodes",
                    limits.max_graph_nodes
                ),
            )
        };
        let mut graph = Graph::with_capacity(limits.max_graph_nodes);
        let mut defined: Vec<NodeId> = vec![0; definitions.len()];
        for index in order {
            defined[index] = lower(&mut graph, &definitions[index].1, &meanings, &defined).map_err(full)?;
        }
        let f: Vec<NodeId> = equations
            .iter()
            .map(|(_, parsed)| lower(&mut graph, parsed, &meanings, &defined))
            .collect::<Result<_, _>>()
            .map_err(full)?;
        let h: Vec<NodeId> = expressions
            .iter()
            .map(|(_, parsed)| lower(&mut graph, parsed, &meanings, &defined))
            .collect::<Result<_, _>>()
            .map_err(full)?;
        let n_variables = nx + nu + np;
        let dynamics_jacobian = jacobian_outputs(&mut graph, &f, nx, nu).map_err(full)?;
        let expressions_jacobian = jacobian_outputs(&mut graph, &h, nx, nu).map_err(full)?;
        let nh = h.len();
        let expression_inputs = (0..nh)
            .map(|row| {
                let by_input = &expressions_jacobian[nh * (1 + nx) + row * nu..nh * (1 + nx) + (row + 1) * nu];
                by_input.iter().any(|&id| graph.constant_value(id) != Some(0.0))
            })
            .collect();
        let dynamics = Tape::new(&graph, n_variables, &f);
        let dynamics_jacobian = Tape::new(&graph, n_variables, &dynamics_jacobian);
        let sizes = ModelSizes {
            expression_nodes,
            graph_nodes: graph.len(),
            dynamics_instructions: dynamics.n_instructions(),
            jacobian_instructions: dynamics_jacobian.n_instructions(),
        };
        Ok(Self {
            states: source.states.to_vec(),
            inputs: source.inputs.to_vec(),
            parameter_names: source.parameters.iter().map(|(name, _)| name.clone()).collect(),
            parameters: source.parameters.iter().map(|(_, value)| *value).collect(),
            expression_fields: expressions.into_iter().map(|(field, _)| field).collect(),
            expression_inputs,
            dynamics,
            dynamics_jacobian,
            expressions: Tape::new(&graph, n_variables, &h),
            expressions_jacobian: Tape::new(&graph, n_variables, &expressions_jacobian),
            sizes,
        })
    }

    /// nx.
    pub fn n_states(&self) -> usize {
        self.states.len()
    }

    /// nu.
    pub fn n_inputs(&self) -> usize {
        self.inputs.len()
    }

    /// The number of further expressions (path constraints).
    pub fn n_expressions(&self) -> usize {
        self.expression_fields.len()
    }

    /// Whether further expression `index` depends on an input: whether its derivative
    /// in some input is not identically zero once simplified (`0*u` does not).
    pub fn expression_uses_inputs(&self, index: usize) -> bool {
        self.expression_inputs[index]
    }

    /// The states' names, in order.
    pub fn state_names(&self) -> &[String] {
        &self.states
    }

    /// The inputs' names, in order.
    pub fn input_names(&self) -> &[String] {
        &self.inputs
    }

    /// The parameters' names, in order.
    pub fn parameter_names(&self) -> &[String] {
        &self.parameter_names
    }

    /// The parameters' values as written.
    pub fn parameters(&self) -> &[f64] {
        &self.parameters
    }

    /// How large the model is.
    pub fn sizes(&self) -> ModelSizes {
        self.sizes
    }

    /// A workspace for this model, with its parameters as written.
    pub fn workspace(&self) -> Workspace {
        let mut workspace = Workspace {
            dynamics: self.dynamics.workspace(),
            dynamics_jacobian: self.dynamics_jacobian.workspace(),
            expressions: self.expressions.workspace(),
            expressions_jacobian: self.expressions_jacobian.workspace(),
            outputs: vec![0.0; self.output_capacity()],
        };
        self.set_parameters(&mut workspace, &self.parameters);
        workspace
    }

    fn output_capacity(&self) -> usize {
        let (nx, nu, nh) = (self.n_states(), self.n_inputs(), self.n_expressions());
        (nx.max(nh)) * (1 + nx + nu)
    }

    /// Sets the parameter values `workspace` evaluates with (as many as the model has).
    pub fn set_parameters(&self, workspace: &mut Workspace, values: &[f64]) {
        let offset = self.n_states() + self.n_inputs();
        for slots in [
            &mut workspace.dynamics,
            &mut workspace.dynamics_jacobian,
            &mut workspace.expressions,
            &mut workspace.expressions_jacobian,
        ] {
            slots[offset..offset + values.len()].copy_from_slice(values);
        }
    }

    fn load(slots: &mut [f64], x: &[f64], u: &[f64]) {
        slots[..x.len()].copy_from_slice(x);
        slots[x.len()..x.len() + u.len()].copy_from_slice(u);
    }

    /// f(x, u) into `f` (nx).
    pub fn derivative(&self, workspace: &mut Workspace, x: &[f64], u: &[f64], f: &mut [f64]) {
        Self::load(&mut workspace.dynamics, x, u);
        self.dynamics.run(&mut workspace.dynamics, f);
    }

    /// f(x, u) into `f` (nx), ∂f/∂x into `f_x` (nx × nx by rows) and ∂f/∂u into `f_u`
    /// (nx × nu by rows), from one run of the tape.
    pub fn derivative_and_jacobian(
        &self,
        workspace: &mut Workspace,
        x: &[f64],
        u: &[f64],
        f: &mut [f64],
        f_x: &mut [f64],
        f_u: &mut [f64],
    ) {
        let (nx, nu) = (self.n_states(), self.n_inputs());
        Self::load(&mut workspace.dynamics_jacobian, x, u);
        let outputs = &mut workspace.outputs[..nx * (1 + nx + nu)];
        self.dynamics_jacobian.run(&mut workspace.dynamics_jacobian, outputs);
        split_jacobian(outputs, nx, nx, nu, f, f_x, f_u);
    }

    /// h(x, u), the further expressions, into `h`.
    pub fn expressions(&self, workspace: &mut Workspace, x: &[f64], u: &[f64], h: &mut [f64]) {
        Self::load(&mut workspace.expressions, x, u);
        self.expressions.run(&mut workspace.expressions, h);
    }

    /// h(x, u) with ∂h/∂x (nh × nx) and ∂h/∂u (nh × nu), by rows.
    pub fn expressions_and_jacobian(
        &self,
        workspace: &mut Workspace,
        x: &[f64],
        u: &[f64],
        h: &mut [f64],
        h_x: &mut [f64],
        h_u: &mut [f64],
    ) {
        let (nh, nx, nu) = (self.n_expressions(), self.n_states(), self.n_inputs());
        Self::load(&mut workspace.expressions_jacobian, x, u);
        let outputs = &mut workspace.outputs[..nh * (1 + nx + nu)];
        self.expressions_jacobian
            .run(&mut workspace.expressions_jacobian, outputs);
        split_jacobian(outputs, nh, nx, nu, h, h_x, h_u);
    }

    /// Refuses a model whose value or derivative is not finite at (x, u), which the
    /// message calls `point` (e.g. "linearise_at"): the error names the equation or
    /// expression, and the variable of a derivative.
    pub fn check_finite_at(&self, x: &[f64], u: &[f64], point: &str) -> Result<(), ModelError> {
        let (nx, nu, nh) = (self.n_states(), self.n_inputs(), self.n_expressions());
        let mut workspace = self.workspace();
        let (mut f, mut f_x, mut f_u) = (vec![0.0; nx], vec![0.0; nx * nx], vec![0.0; nx * nu]);
        self.derivative_and_jacobian(&mut workspace, x, u, &mut f, &mut f_x, &mut f_u);
        let (mut h, mut h_x, mut h_u) = (vec![0.0; nh], vec![0.0; nh * nx], vec![0.0; nh * nu]);
        self.expressions_and_jacobian(&mut workspace, x, u, &mut h, &mut h_x, &mut h_u);
        let variables: Vec<&String> = self.states.iter().chain(&self.inputs).collect();
        let fields: Vec<String> = self
            .states
            .iter()
            .map(|state| format!("ode.{state}"))
            .chain(self.expression_fields.iter().cloned())
            .collect();
        let rows = (0..nx)
            .map(|i| (i, f[i], &f_x[i * nx..(i + 1) * nx], &f_u[i * nu..(i + 1) * nu]))
            .chain((0..nh).map(|i| (nx + i, h[i], &h_x[i * nx..(i + 1) * nx], &h_u[i * nu..(i + 1) * nu])));
        for (row, value, by_state, by_input) in rows {
            if !value.is_finite() {
                return Err(ModelError::model(&fields[row], format!("is {value} at {point}")));
            }
            if let Some(column) = by_state.iter().chain(by_input).position(|d| !d.is_finite()) {
                return Err(ModelError::model(
                    &fields[row],
                    format!("its derivative in `{}` is not finite at {point}", variables[column]),
                ));
            }
        }
        Ok(())
    }
}

/// Splits a Jacobian tape's outputs [g; g_x by rows; g_u by rows] of n rows.
fn split_jacobian(outputs: &[f64], n: usize, nx: usize, nu: usize, g: &mut [f64], g_x: &mut [f64], g_u: &mut [f64]) {
    g[..n].copy_from_slice(&outputs[..n]);
    g_x[..n * nx].copy_from_slice(&outputs[n..n + n * nx]);
    g_u[..n * nu].copy_from_slice(&outputs[n + n * nx..n * (1 + nx + nu)]);
}

fn check_name(field: &str, name: &str, meanings: &HashMap<&str, Meaning>) -> Result<(), ModelError> {
    if !is_identifier(name) {
        return Err(ModelError::model(
            field,
            format!("`{name}` is not a name (a letter or _, then letters, digits or _)"),
        ));
    }
    if Function::named(name).is_some() {
        return Err(ModelError::model(field, format!("`{name}` is the name of a function")));
    }
    if meanings.contains_key(name) {
        return Err(ModelError::model(field, format!("the name `{name}` is used twice")));
    }
    Ok(())
}

/// The definitions in an order in which each comes after those it uses (Kahn's
/// algorithm, without recursion); a cycle is refused, naming it.
fn definition_order(
    definitions: &[(String, Parsed)],
    meanings: &HashMap<&str, Meaning>,
) -> Result<Vec<usize>, ModelError> {
    let n = definitions.len();
    let uses: Vec<Vec<usize>> = definitions
        .iter()
        .map(|(_, parsed)| {
            let mut used: Vec<usize> = parsed
                .names()
                .filter_map(|(name, _)| match meanings.get(name) {
                    Some(Meaning::Definition(index)) => Some(*index),
                    _ => None,
                })
                .collect();
            used.sort_unstable();
            used.dedup();
            used
        })
        .collect();
    let mut users: Vec<Vec<usize>> = vec![Vec::new(); n];
    let mut waiting: Vec<usize> = uses.iter().map(Vec::len).collect();
    for (user, used) in uses.iter().enumerate() {
        for &index in used {
            users[index].push(user);
        }
    }
    let mut ready: Vec<usize> = (0..n).filter(|&index| waiting[index] == 0).collect();
    let mut order = Vec::with_capacity(n);
    while let Some(index) = ready.pop() {
        order.push(index);
        for &user in &users[index] {
            waiting[user] -= 1;
            if waiting[user] == 0 {
                ready.push(user);
            }
        }
    }
    if order.len() == n {
        return Ok(order);
    }
    // Walk from a definition left waiting along what it uses that is also waiting
    // until a definition repeats: that is a cycle.
    let Some(start) = (0..n).find(|&index| waiting[index] > 0) else {
        return Ok(order);
    };
    let mut seen = vec![usize::MAX; n];
    let mut path = Vec::new();
    let mut at = start;
    while seen[at] == usize::MAX {
        seen[at] = path.len();
        path.push(at);
        at = uses[at].iter().copied().find(|&used| waiting[used] > 0).unwrap_or(at);
    }
    let cycle: Vec<&str> = path[seen[at]..]
        .iter()
        .chain(std::iter::once(&at))
        .map(|&index| definitions[index].0.trim_start_matches("definitions."))
        .collect();
    Err(ModelError::model(
        definitions[at].0.clone(),
        format!("is defined in a cycle: {}", cycle.join(" → ")),
    ))
}

/// The graph node of a parsed expression (its nodes come children first, so one
/// sweep suffices).
fn lower(
    graph: &mut Graph,
    parsed: &Parsed,
    meanings: &HashMap<&str, Meaning>,
    defined: &[NodeId],
) -> Result<NodeId, Full> {
    let mut ids: Vec<NodeId> = Vec::with_capacity(parsed.nodes.len());
    for node in &parsed.nodes {
        let id = match node {
            Ast::Number(value) => graph.constant(*value)?,
            Ast::Name { name, .. } => match meanings.get(name.as_str()) {
                Some(Meaning::Variable(index)) => graph.variable(*index)?,
                Some(Meaning::Definition(index)) => defined[*index],
                // Resolved before lowering.
                None => graph.constant(f64::NAN)?,
            },
            Ast::Negate(a) => graph.unary(Unary::Negate, ids[*a])?,
            Ast::Add(a, b) => graph.binary(Binary::Add, ids[*a], ids[*b])?,
            Ast::Subtract(a, b) => graph.binary(Binary::Subtract, ids[*a], ids[*b])?,
            Ast::Multiply(a, b) => graph.binary(Binary::Multiply, ids[*a], ids[*b])?,
            Ast::Divide(a, b) => graph.binary(Binary::Divide, ids[*a], ids[*b])?,
            Ast::Power(a, b) => graph.binary(Binary::Power, ids[*a], ids[*b])?,
            Ast::Call { function, arguments } => {
                let a = ids[arguments[0]];
                let unary = match function {
                    Function::Sin => Some(Unary::Sin),
                    Function::Cos => Some(Unary::Cos),
                    Function::Tan => Some(Unary::Tan),
                    Function::Asin => Some(Unary::Asin),
                    Function::Acos => Some(Unary::Acos),
                    Function::Atan => Some(Unary::Atan),
                    Function::Sinh => Some(Unary::Sinh),
                    Function::Cosh => Some(Unary::Cosh),
                    Function::Tanh => Some(Unary::Tanh),
                    Function::Exp => Some(Unary::Exp),
                    Function::Log => Some(Unary::Log),
                    Function::Sqrt => Some(Unary::Sqrt),
                    Function::Abs => Some(Unary::Abs),
                    Function::Atan2 | Function::Min | Function::Max => None,
                };
                match unary {
                    Some(op) => graph.unary(op, a)?,
                    None => {
                        let op = match function {
                            Function::Atan2 => Binary::Atan2,
                            Function::Min => Binary::Min,
                            _ => Binary::Max,
                        };
                        graph.binary(op, a, ids[arguments[1]])?
                    }
                }
            }
        };
        ids.push(id);
    }
    Ok(ids[parsed.root])
}

/// The outputs [g; ∂g/∂x by rows; ∂g/∂u by rows] of the nodes `g`.
fn jacobian_outputs(graph: &mut Graph, g: &[NodeId], nx: usize, nu: usize) -> Result<Vec<NodeId>, Full> {
    let n = g.len();
    let mut columns = Vec::with_capacity(nx + nu);
    for variable in 0..nx + nu {
        columns.push(graph.derivatives(g, variable as u32)?);
    }
    let mut outputs = Vec::with_capacity(n * (1 + nx + nu));
    outputs.extend_from_slice(g);
    // ∂g/∂x then ∂g/∂u, each by rows: row i takes entry i of each variable's column.
    let (by_state, by_input) = columns.split_at(nx);
    for block in [by_state, by_input] {
        for row in 0..n {
            outputs.extend(block.iter().map(|column| column[row]));
        }
    }
    Ok(outputs)
}
