//! The flat tape: the nodes an output set needs, in topological order, as instructions
//! on slots of one work array (CasADi's SX virtual machine is the model). Evaluating it
//! writes the variables into their slots and runs the instructions once; it allocates
//! nothing.
//!
//! Slots: the variables first, then the constants (written once, when a workspace is
//! made), then one slot per instruction. A slot is reused once the last instruction
//! that reads it has run, so the work array is as long as the most values alive at
//! once, not as the graph.

use crate::graph::{Binary, Graph, Node, NodeId, Unary};

/// One instruction: `slots[destination] = op(slots[a], slots[b])`.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Instruction {
    Unary {
        op: Unary,
        a: u32,
        destination: u32,
    },
    Binary {
        op: Binary,
        a: u32,
        b: u32,
        destination: u32,
    },
    PowerInteger {
        a: u32,
        n: i32,
        destination: u32,
    },
}

/// A compiled set of outputs of the graph.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Tape {
    n_variables: usize,
    /// The constants' slots and values.
    constants: Vec<(u32, f64)>,
    instructions: Vec<Instruction>,
    /// The slot of each output.
    outputs: Vec<u32>,
    n_slots: usize,
}

impl Tape {
    /// The tape of `outputs`, of a graph whose variables are 0 … n_variables − 1.
    pub(crate) fn new(graph: &Graph, n_variables: usize, outputs: &[NodeId]) -> Self {
        let Some(&last) = outputs.iter().max() else {
            return Self {
                n_variables,
                constants: Vec::new(),
                instructions: Vec::new(),
                outputs: Vec::new(),
                n_slots: n_variables,
            };
        };
        let size = last as usize + 1;
        // The nodes the outputs need, marked from the outputs down (ids descend, so one
        // sweep suffices), with the last instruction that reads each.
        let mut needed = vec![false; size];
        for &output in outputs {
            needed[output as usize] = true;
        }
        for id in (0..size).rev() {
            if !needed[id] {
                continue;
            }
            for child in children(graph.node(id as NodeId)) {
                needed[child as usize] = true;
            }
        }
        let mut last_use = vec![0_usize; size];
        let mut order = 0;
        for (id, _) in needed.iter().enumerate().filter(|(_, needed)| **needed) {
            if is_instruction(graph.node(id as NodeId)) {
                for child in children(graph.node(id as NodeId)) {
                    last_use[child as usize] = order;
                }
                order += 1;
            }
        }
        let mut is_output = vec![false; size];
        for &output in outputs {
            is_output[output as usize] = true;
        }
        // Slot assignment with a free list; variables, constants and outputs keep theirs.
        let mut slot_of = vec![u32::MAX; size];
        let mut constants = Vec::new();
        let mut n_slots = n_variables;
        for id in 0..size {
            if !needed[id] {
                continue;
            }
            match graph.node(id as NodeId) {
                Node::Variable(index) => slot_of[id] = index,
                Node::Constant(bits) => {
                    slot_of[id] = n_slots as u32;
                    constants.push((n_slots as u32, f64::from_bits(bits)));
                    n_slots += 1;
                }
                _ => {}
            }
        }
        let mut free: Vec<u32> = Vec::new();
        let mut instructions = Vec::with_capacity(order);
        let mut step = 0;
        for id in 0..size {
            let node = graph.node(id as NodeId);
            if !needed[id] || !is_instruction(node) {
                continue;
            }
            let slot = |child: NodeId| slot_of[child as usize];
            let destination = free.pop().unwrap_or_else(|| {
                n_slots += 1;
                (n_slots - 1) as u32
            });
            instructions.push(match node {
                Node::Unary(op, a) => Instruction::Unary {
                    op,
                    a: slot(a),
                    destination,
                },
                Node::Binary(op, a, b) => Instruction::Binary {
                    op,
                    a: slot(a),
                    b: slot(b),
                    destination,
                },
                Node::PowerInteger(a, n) => Instruction::PowerInteger {
                    a: slot(a),
                    n,
                    destination,
                },
                Node::Constant(_) | Node::Variable(_) => unreachable!("not an instruction"),
            });
            slot_of[id] = destination;
            // The children whose last reader this is give their slots back after it (its
            // own slot was taken before, so it never overwrites what it reads).
            let mut previous = None;
            for child in children(node) {
                let released = child as usize;
                if previous != Some(child)
                    && last_use[released] == step
                    && !is_output[released]
                    && is_instruction(graph.node(child))
                {
                    free.push(slot_of[released]);
                }
                previous = Some(child);
            }
            step += 1;
        }
        Self {
            n_variables,
            constants,
            instructions,
            outputs: outputs.iter().map(|&output| slot_of[output as usize]).collect(),
            n_slots,
        }
    }

    /// A work array for this tape, with its constants in place.
    pub(crate) fn workspace(&self) -> Vec<f64> {
        let mut slots = vec![0.0; self.n_slots];
        for &(slot, value) in &self.constants {
            slots[slot as usize] = value;
        }
        slots
    }

    pub(crate) fn n_instructions(&self) -> usize {
        self.instructions.len()
    }

    /// Runs the tape on `slots` (a [`Tape::workspace`] whose first slots hold the
    /// variables) and writes the outputs to `outputs`.
    pub(crate) fn run(&self, slots: &mut [f64], outputs: &mut [f64]) {
        debug_assert_eq!(slots.len(), self.n_slots);
        debug_assert!(self.n_variables <= slots.len());
        for instruction in &self.instructions {
            match *instruction {
                Instruction::Unary { op, a, destination } => {
                    slots[destination as usize] = op.apply(slots[a as usize]);
                }
                Instruction::Binary { op, a, b, destination } => {
                    slots[destination as usize] = op.apply(slots[a as usize], slots[b as usize]);
                }
                Instruction::PowerInteger { a, n, destination } => {
                    slots[destination as usize] = slots[a as usize].powi(n);
                }
            }
        }
        for (output, &slot) in outputs.iter_mut().zip(&self.outputs) {
            *output = slots[slot as usize];
        }
    }
}

fn is_instruction(node: Node) -> bool {
    !matches!(node, Node::Constant(_) | Node::Variable(_))
}

/// A node's children (none, one or two).
fn children(node: Node) -> impl Iterator<Item = NodeId> {
    let (first, second) = match node {
        Node::Constant(_) | Node::Variable(_) => (None, None),
        Node::Unary(_, a) | Node::PowerInteger(a, _) => (Some(a), None),
        Node::Binary(_, a, b) => (Some(a), Some(b)),
    };
    first.into_iter().chain(second)
}
