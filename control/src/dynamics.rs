//! A plant as the nonlinear controller, its extended Kalman filter and the simulation
//! see it: ẋ = f(x, u) with n states and m inputs, and its exact Jacobians. Two plants
//! implement it: the built-in cart-pendulum ([`CartPendulum`], differentiated by hand)
//! and a model written as equations ([`ModelDynamics`], compiled by zmpc-model).
//!
//! Each implementation owns what its evaluations need, so that an evaluation allocates
//! nothing; a host clones a plant's dynamics per controller with [`Dynamics::boxed`].
#![allow(non_snake_case)]

use std::fmt::Debug;
use std::sync::Arc;

use zmpc_model::{Model, Workspace};

use crate::plant::CartPendulum;

/// ẋ = f(x, u) with its Jacobians.
pub trait Dynamics: Debug + Send + Sync {
    /// The number of states n.
    fn n_states(&self) -> usize;
    /// The number of inputs m.
    fn n_inputs(&self) -> usize;
    /// f(x, u) into `f` (n).
    fn derivative(&mut self, x: &[f64], u: &[f64], f: &mut [f64]);
    /// f(x, u) into `f`, ∂f/∂x into `f_x` (n × n, row-major) and ∂f/∂u into `f_u`
    /// (n × m, row-major).
    fn derivative_and_jacobian(&mut self, x: &[f64], u: &[f64], f: &mut [f64], f_x: &mut [f64], f_u: &mut [f64]);
    /// The path expressions h(x, u) into `h`, ∂h/∂x into `h_x` (one row of n per
    /// expression) and ∂h/∂u into `h_u` (one row of m per expression); a plant without
    /// path expressions writes nothing.
    fn path_and_jacobian(&mut self, _x: &[f64], _u: &[f64], _h: &mut [f64], _h_x: &mut [f64], _h_u: &mut [f64]) {}
    /// A copy of these dynamics with buffers of its own.
    fn boxed(&self) -> Box<dyn Dynamics>;
}

impl Clone for Box<dyn Dynamics> {
    fn clone(&self) -> Self {
        self.boxed()
    }
}

impl Dynamics for CartPendulum {
    fn n_states(&self) -> usize {
        4
    }

    fn n_inputs(&self) -> usize {
        1
    }

    fn derivative(&mut self, x: &[f64], u: &[f64], f: &mut [f64]) {
        f.copy_from_slice(&CartPendulum::derivative(self, &cart_state(x), u[0]));
    }

    fn derivative_and_jacobian(&mut self, x: &[f64], u: &[f64], f: &mut [f64], f_x: &mut [f64], f_u: &mut [f64]) {
        let (derivative, J_s, J_F) = CartPendulum::derivative_and_jacobian(self, &cart_state(x), u[0]);
        f.copy_from_slice(&derivative);
        f_x.copy_from_slice(J_s.as_flattened());
        f_u.copy_from_slice(&J_F);
    }

    fn boxed(&self) -> Box<dyn Dynamics> {
        Box::new(*self)
    }
}

fn cart_state(x: &[f64]) -> [f64; 4] {
    [x[0], x[1], x[2], x[3]]
}

/// A compiled model with its evaluation workspace and parameter values.
#[derive(Debug, Clone)]
pub struct ModelDynamics {
    model: Arc<Model>,
    workspace: Workspace,
}

impl ModelDynamics {
    /// The dynamics of `model` with the parameter values it was compiled with.
    pub fn new(model: Arc<Model>) -> Self {
        let workspace = model.workspace();
        Self { model, workspace }
    }

    /// The compiled model.
    pub fn model(&self) -> &Model {
        &self.model
    }

    /// Replaces the parameters' values (one per parameter, in the model's order).
    pub fn set_parameters(&mut self, values: &[f64]) {
        self.model.set_parameters(&mut self.workspace, values);
    }
}

impl Dynamics for ModelDynamics {
    fn n_states(&self) -> usize {
        self.model.n_states()
    }

    fn n_inputs(&self) -> usize {
        self.model.n_inputs()
    }

    fn derivative(&mut self, x: &[f64], u: &[f64], f: &mut [f64]) {
        self.model.derivative(&mut self.workspace, x, u, f);
    }

    fn derivative_and_jacobian(&mut self, x: &[f64], u: &[f64], f: &mut [f64], f_x: &mut [f64], f_u: &mut [f64]) {
        self.model
            .derivative_and_jacobian(&mut self.workspace, x, u, f, f_x, f_u);
    }

    fn path_and_jacobian(&mut self, x: &[f64], u: &[f64], h: &mut [f64], h_x: &mut [f64], h_u: &mut [f64]) {
        self.model
            .expressions_and_jacobian(&mut self.workspace, x, u, h, h_x, h_u);
    }

    fn boxed(&self) -> Box<dyn Dynamics> {
        Box::new(self.clone())
    }
}
