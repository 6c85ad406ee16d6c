//! The expression graph: every distinct subexpression once (hash-consing), children
//! before parents, with the algebraic simplifications that keep derivatives small
//! (x·0 = 0, x·1 = x, x + 0 = x, constants folded), and symbolic differentiation on it.
//!
//! A node's id is its index, and a node is made only after its children, so the ids
//! are a topological order: evaluation and differentiation sweep them in order, with
//! no recursion. Differentiating in one variable makes each node's derivative once,
//! from its children's (forward mode on the graph), so the derivative graph shares
//! subexpressions with the function and between the Jacobian's entries, as CasADi's SX
//! graphs do.

use std::collections::HashMap;

/// A node's index in the graph.
pub(crate) type NodeId = u32;

/// A one-argument operation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub(crate) enum Unary {
    Negate,
    Sin,
    Cos,
    Tan,
    Asin,
    Acos,
    Atan,
    Sinh,
    Cosh,
    Tanh,
    Exp,
    Log,
    Sqrt,
    Abs,
    /// −1, 0 or 1 (the derivative of `abs`).
    Sign,
    /// 1 where the argument is positive, else 0 (the derivatives of `min` and `max`).
    Positive,
}

impl Unary {
    pub(crate) fn apply(self, a: f64) -> f64 {
        match self {
            Unary::Negate => -a,
            Unary::Sin => a.sin(),
            Unary::Cos => a.cos(),
            Unary::Tan => a.tan(),
            Unary::Asin => a.asin(),
            Unary::Acos => a.acos(),
            Unary::Atan => a.atan(),
            Unary::Sinh => a.sinh(),
            Unary::Cosh => a.cosh(),
            Unary::Tanh => a.tanh(),
            Unary::Exp => a.exp(),
            Unary::Log => a.ln(),
            Unary::Sqrt => a.sqrt(),
            Unary::Abs => a.abs(),
            Unary::Sign => {
                if a > 0.0 {
                    1.0
                } else if a < 0.0 {
                    -1.0
                } else {
                    0.0
                }
            }
            Unary::Positive => {
                if a > 0.0 {
                    1.0
                } else {
                    0.0
                }
            }
        }
    }
}

/// A two-argument operation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub(crate) enum Binary {
    Add,
    Subtract,
    Multiply,
    Divide,
    /// a^b for a b that is not a small integer constant.
    Power,
    Atan2,
    Min,
    Max,
}

impl Binary {
    pub(crate) fn apply(self, a: f64, b: f64) -> f64 {
        match self {
            Binary::Add => a + b,
            Binary::Subtract => a - b,
            Binary::Multiply => a * b,
            Binary::Divide => a / b,
            Binary::Power => a.powf(b),
            Binary::Atan2 => a.atan2(b),
            // Written out rather than f64::min, which returns the other argument for a
            // NaN: a NaN here must stay one, to be refused.
            Binary::Min => {
                if a.is_nan() || b.is_nan() {
                    f64::NAN
                } else if a <= b {
                    a
                } else {
                    b
                }
            }
            Binary::Max => {
                if a.is_nan() || b.is_nan() {
                    f64::NAN
                } else if a >= b {
                    a
                } else {
                    b
                }
            }
        }
    }

    fn commutes(self) -> bool {
        matches!(self, Binary::Add | Binary::Multiply | Binary::Min | Binary::Max)
    }
}

/// Integer exponents up to this size become [`Node::PowerInteger`]: exact, cheap, and
/// differentiable at a negative base.
pub(crate) const MAX_INTEGER_EXPONENT: i32 = 64;

/// One node.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub(crate) enum Node {
    /// A constant, by its bits (so that nodes hash).
    Constant(u64),
    /// Variable i of the tape's inputs (states, then inputs, then parameters).
    Variable(u32),
    Unary(Unary, NodeId),
    Binary(Binary, NodeId, NodeId),
    /// a^n for an integer n.
    PowerInteger(NodeId, i32),
}

/// The graph, with the index that finds a node already made.
#[derive(Debug, Clone, Default)]
pub(crate) struct Graph {
    nodes: Vec<Node>,
    index: HashMap<Node, NodeId>,
    /// Most nodes the graph may hold; past it every new node is refused.
    capacity: usize,
}

/// The graph grew past its capacity.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Full;

impl Graph {
    pub(crate) fn with_capacity(capacity: usize) -> Self {
        Self {
            nodes: Vec::new(),
            index: HashMap::new(),
            capacity,
        }
    }

    pub(crate) fn len(&self) -> usize {
        self.nodes.len()
    }

    pub(crate) fn node(&self, id: NodeId) -> Node {
        self.nodes[id as usize]
    }

    fn make(&mut self, node: Node) -> Result<NodeId, Full> {
        if let Some(&id) = self.index.get(&node) {
            return Ok(id);
        }
        if self.nodes.len() >= self.capacity {
            return Err(Full);
        }
        let id = self.nodes.len() as NodeId;
        self.nodes.push(node);
        self.index.insert(node, id);
        Ok(id)
    }

    /// The constant `value` (−0 is 0: the two behave alike here).
    pub(crate) fn constant(&mut self, value: f64) -> Result<NodeId, Full> {
        let value = if value == 0.0 { 0.0 } else { value };
        self.make(Node::Constant(value.to_bits()))
    }

    pub(crate) fn variable(&mut self, index: u32) -> Result<NodeId, Full> {
        self.make(Node::Variable(index))
    }

    /// The value of a constant node.
    pub(crate) fn constant_value(&self, id: NodeId) -> Option<f64> {
        match self.node(id) {
            Node::Constant(bits) => Some(f64::from_bits(bits)),
            _ => None,
        }
    }

    fn is(&self, id: NodeId, value: f64) -> bool {
        self.constant_value(id) == Some(value)
    }

    pub(crate) fn unary(&mut self, op: Unary, a: NodeId) -> Result<NodeId, Full> {
        if let Some(value) = self.constant_value(a) {
            return self.constant(op.apply(value));
        }
        match (op, self.node(a)) {
            (Unary::Negate, Node::Unary(Unary::Negate, inner)) => Ok(inner),
            _ => self.make(Node::Unary(op, a)),
        }
    }

    pub(crate) fn binary(&mut self, op: Binary, a: NodeId, b: NodeId) -> Result<NodeId, Full> {
        if let (Some(x), Some(y)) = (self.constant_value(a), self.constant_value(b)) {
            return self.constant(op.apply(x, y));
        }
        match op {
            Binary::Add if self.is(a, 0.0) => return Ok(b),
            Binary::Add | Binary::Subtract if self.is(b, 0.0) => return Ok(a),
            Binary::Subtract if self.is(a, 0.0) => return self.unary(Unary::Negate, b),
            Binary::Subtract if a == b => return self.constant(0.0),
            Binary::Add => {
                // a + (−b) = a − b, (−a) + b = b − a.
                if let Node::Unary(Unary::Negate, inner) = self.node(b) {
                    return self.binary(Binary::Subtract, a, inner);
                }
                if let Node::Unary(Unary::Negate, inner) = self.node(a) {
                    return self.binary(Binary::Subtract, b, inner);
                }
            }
            Binary::Subtract => {
                if let Node::Unary(Unary::Negate, inner) = self.node(b) {
                    return self.binary(Binary::Add, a, inner);
                }
            }
            Binary::Multiply if self.is(a, 0.0) || self.is(b, 0.0) => return self.constant(0.0),
            Binary::Multiply if self.is(a, 1.0) => return Ok(b),
            Binary::Multiply if self.is(b, 1.0) => return Ok(a),
            Binary::Multiply if self.is(a, -1.0) => return self.unary(Unary::Negate, b),
            Binary::Multiply if self.is(b, -1.0) => return self.unary(Unary::Negate, a),
            Binary::Multiply if a == b => return self.power_integer(a, 2),
            Binary::Divide if self.is(b, 1.0) => return Ok(a),
            Binary::Divide if self.is(a, 0.0) => return self.constant(0.0),
            Binary::Power => {
                if let Some(exponent) = self.constant_value(b)
                    && exponent.fract() == 0.0
                    && exponent.abs() <= f64::from(MAX_INTEGER_EXPONENT)
                {
                    return self.power_integer(a, exponent as i32);
                }
            }
            _ => {}
        }
        let (a, b) = if op.commutes() && b < a { (b, a) } else { (a, b) };
        self.make(Node::Binary(op, a, b))
    }

    pub(crate) fn power_integer(&mut self, a: NodeId, n: i32) -> Result<NodeId, Full> {
        if let Some(value) = self.constant_value(a) {
            return self.constant(value.powi(n));
        }
        match n {
            0 => self.constant(1.0),
            1 => Ok(a),
            _ => match self.node(a) {
                Node::PowerInteger(base, m) if m.checked_mul(n).is_some_and(|k| k.abs() <= MAX_INTEGER_EXPONENT) => {
                    self.power_integer(base, m * n)
                }
                _ => self.make(Node::PowerInteger(a, n)),
            },
        }
    }

    fn add(&mut self, a: NodeId, b: NodeId) -> Result<NodeId, Full> {
        self.binary(Binary::Add, a, b)
    }

    fn subtract(&mut self, a: NodeId, b: NodeId) -> Result<NodeId, Full> {
        self.binary(Binary::Subtract, a, b)
    }

    fn multiply(&mut self, a: NodeId, b: NodeId) -> Result<NodeId, Full> {
        self.binary(Binary::Multiply, a, b)
    }

    fn divide(&mut self, a: NodeId, b: NodeId) -> Result<NodeId, Full> {
        self.binary(Binary::Divide, a, b)
    }

    /// The derivatives of the nodes `of` in variable `variable`: each node's derivative
    /// is made once, from its children's, in the order of the ids.
    pub(crate) fn derivatives(&mut self, of: &[NodeId], variable: u32) -> Result<Vec<NodeId>, Full> {
        let Some(&last) = of.iter().max() else {
            return Ok(Vec::new());
        };
        let zero = self.constant(0.0)?;
        let one = self.constant(1.0)?;
        // Only the nodes up to the last output matter; nodes made while differentiating
        // come after them and are never asked for.
        let mut derivative = vec![zero; last as usize + 1];
        for id in 0..=last {
            let d = |node: NodeId| derivative[node as usize];
            let value = match self.node(id) {
                Node::Constant(_) => zero,
                Node::Variable(index) => {
                    if index == variable {
                        one
                    } else {
                        zero
                    }
                }
                Node::Unary(op, a) => {
                    let da = d(a);
                    if da == zero {
                        zero
                    } else {
                        let factor = self.unary_derivative(op, id, a)?;
                        self.multiply(factor, da)?
                    }
                }
                Node::PowerInteger(a, n) => {
                    let da = d(a);
                    if da == zero {
                        zero
                    } else {
                        let power = self.power_integer(a, n - 1)?;
                        let n = self.constant(f64::from(n))?;
                        let factor = self.multiply(n, power)?;
                        self.multiply(factor, da)?
                    }
                }
                Node::Binary(op, a, b) => {
                    let (da, db) = (d(a), d(b));
                    if da == zero && db == zero {
                        zero
                    } else {
                        self.binary_derivative(op, id, (a, da), (b, db))?
                    }
                }
            };
            derivative[id as usize] = value;
        }
        Ok(of.iter().map(|&node| derivative[node as usize]).collect())
    }

    /// f'(a) of the node `id` = op(a).
    fn unary_derivative(&mut self, op: Unary, id: NodeId, a: NodeId) -> Result<NodeId, Full> {
        let one = self.constant(1.0)?;
        match op {
            Unary::Negate => self.constant(-1.0),
            Unary::Sin => self.unary(Unary::Cos, a),
            Unary::Cos => {
                let sin = self.unary(Unary::Sin, a)?;
                self.unary(Unary::Negate, sin)
            }
            // 1 + tan².
            Unary::Tan => {
                let square = self.power_integer(id, 2)?;
                self.add(one, square)
            }
            // ±1/√(1 − a²).
            Unary::Asin | Unary::Acos => {
                let square = self.power_integer(a, 2)?;
                let rest = self.subtract(one, square)?;
                let root = self.unary(Unary::Sqrt, rest)?;
                let inverse = self.divide(one, root)?;
                if op == Unary::Asin {
                    Ok(inverse)
                } else {
                    self.unary(Unary::Negate, inverse)
                }
            }
            Unary::Atan => {
                let square = self.power_integer(a, 2)?;
                let sum = self.add(one, square)?;
                self.divide(one, sum)
            }
            Unary::Sinh => self.unary(Unary::Cosh, a),
            Unary::Cosh => self.unary(Unary::Sinh, a),
            // 1 − tanh².
            Unary::Tanh => {
                let square = self.power_integer(id, 2)?;
                self.subtract(one, square)
            }
            Unary::Exp => Ok(id),
            Unary::Log => self.divide(one, a),
            // 1/(2√a).
            Unary::Sqrt => {
                let two = self.constant(2.0)?;
                let twice = self.multiply(two, id)?;
                self.divide(one, twice)
            }
            Unary::Abs => self.unary(Unary::Sign, a),
            Unary::Sign | Unary::Positive => self.constant(0.0),
        }
    }

    /// d(op(a, b)) of the node `id` from (a, da) and (b, db).
    fn binary_derivative(
        &mut self,
        op: Binary,
        id: NodeId,
        (a, da): (NodeId, NodeId),
        (b, db): (NodeId, NodeId),
    ) -> Result<NodeId, Full> {
        match op {
            Binary::Add => self.add(da, db),
            Binary::Subtract => self.subtract(da, db),
            Binary::Multiply => {
                let left = self.multiply(da, b)?;
                let right = self.multiply(a, db)?;
                self.add(left, right)
            }
            // (da − (a/b)·db)/b.
            Binary::Divide => {
                let quotient_db = self.multiply(id, db)?;
                let numerator = self.subtract(da, quotient_db)?;
                self.divide(numerator, b)
            }
            // a^b·(db·ln a + b·da/a); with a constant b, b·a^(b−1)·da.
            Binary::Power => {
                if let Some(exponent) = self.constant_value(b) {
                    let lower = self.constant(exponent - 1.0)?;
                    let power = self.binary(Binary::Power, a, lower)?;
                    let factor = self.multiply(b, power)?;
                    return self.multiply(factor, da);
                }
                let log = self.unary(Unary::Log, a)?;
                let by_exponent = self.multiply(db, log)?;
                let ratio = self.divide(da, a)?;
                let by_base = self.multiply(b, ratio)?;
                let sum = self.add(by_exponent, by_base)?;
                self.multiply(id, sum)
            }
            // atan2(a, b): (b·da − a·db)/(a² + b²).
            Binary::Atan2 => {
                let left = self.multiply(b, da)?;
                let right = self.multiply(a, db)?;
                let numerator = self.subtract(left, right)?;
                let a2 = self.power_integer(a, 2)?;
                let b2 = self.power_integer(b, 2)?;
                let denominator = self.add(a2, b2)?;
                self.divide(numerator, denominator)
            }
            // min picks a where a ≤ b: db + [b − a > 0]·(da − db) (at a tie, db); max
            // picks a where a ≥ b: db + [a − b > 0]·(da − db).
            Binary::Min | Binary::Max => {
                let gap = if op == Binary::Min {
                    self.subtract(b, a)?
                } else {
                    self.subtract(a, b)?
                };
                let picks_a = self.unary(Unary::Positive, gap)?;
                let change = self.subtract(da, db)?;
                let switched = self.multiply(picks_a, change)?;
                self.add(db, switched)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn equal_subexpressions_are_one_node() {
        let mut graph = Graph::with_capacity(100);
        let x = graph.variable(0).expect("room");
        let y = graph.variable(1).expect("room");
        let first = graph.binary(Binary::Add, x, y).expect("room");
        let second = graph.binary(Binary::Add, y, x).expect("room");
        assert_eq!(first, second);
        let sin = graph.unary(Unary::Sin, first).expect("room");
        assert_eq!(graph.unary(Unary::Sin, second), Ok(sin));
        assert_eq!(graph.len(), 4);
    }

    #[test]
    fn simplifications_hold() {
        let mut graph = Graph::with_capacity(100);
        let x = graph.variable(0).expect("room");
        let zero = graph.constant(0.0).expect("room");
        let one = graph.constant(1.0).expect("room");
        assert_eq!(graph.binary(Binary::Multiply, x, zero), Ok(zero));
        assert_eq!(graph.binary(Binary::Multiply, one, x), Ok(x));
        assert_eq!(graph.binary(Binary::Add, zero, x), Ok(x));
        assert_eq!(graph.binary(Binary::Subtract, x, x), Ok(zero));
        let negative = graph.unary(Unary::Negate, x).expect("room");
        assert_eq!(graph.unary(Unary::Negate, negative), Ok(x));
        let two = graph.constant(2.0).expect("room");
        let square = graph.binary(Binary::Power, x, two).expect("room");
        assert_eq!(graph.node(square), Node::PowerInteger(x, 2));
        assert_eq!(graph.binary(Binary::Multiply, x, x), Ok(square));
        let three = graph.constant(3.0).expect("room");
        let folded = graph.binary(Binary::Power, two, three).expect("room");
        assert_eq!(graph.constant_value(folded), Some(8.0));
    }

    #[test]
    fn a_full_graph_refuses_new_nodes_but_finds_old_ones() {
        let mut graph = Graph::with_capacity(2);
        let x = graph.variable(0).expect("room");
        let y = graph.variable(1).expect("room");
        assert_eq!(graph.variable(0), Ok(x));
        assert_eq!(graph.binary(Binary::Add, x, y), Err(Full));
    }
}
