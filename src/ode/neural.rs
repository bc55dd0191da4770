//! The neural ODE dynamics model of NLBAC (Algorithm 1).
//!
//! The vector field `F_psi(x, u, t_in)` is an MLP on `[x, u, t_in]`
//! (`x` the unscaled state, `u` the action, `t_in` a time input) with ReLU
//! hidden layers. One control interval is predicted as
//! `x_hat(t + dt) = x + integral_0^dt F_psi(x_hat(s), u, t_in) ds` with `u`
//! and `t_in` held constant over the interval (the reference's field ignores
//! the integration variable). The default solver is one explicit Euler step,
//! as the paper's authors run it; midpoint, RK4 and adaptive Dopri5 are
//! options. Gradients flow through the solver steps, both to the parameters
//! (training) and to `x` and `u` (the CBF/CLF terms of the policy loss).
//!
//! Parameter names follow the reference's `nn.Sequential`: `net.0`, `net.2`,
//! `net.4`, `net.6`.

use candle_core::{Tensor, Var};

use super::{Solver, SolverKind, VectorField};
use crate::error::{NlbacError, Result};
use crate::nn::{Init, Mlp, Parameterized};
use crate::optim::Adam;
use crate::rng::SeedRng;

/// `F_psi` with its time input held at `t_in` `(B, 1)`.
/// With `frozen`, the parameters are constants (gradients reach `x`, `u` only).
struct HeldTimeField<'a> {
    net: &'a Mlp,
    t_in: &'a Tensor,
    frozen: bool,
}

impl VectorField for HeldTimeField<'_> {
    fn eval(&self, _t: &Tensor, x: &Tensor, u: &Tensor) -> Result<Tensor> {
        let input = Tensor::cat(&[x, u, self.t_in], 1)?;
        if self.frozen {
            self.net.forward_frozen(&input)
        } else {
            self.net.forward(&input)
        }
    }
}

/// A learned continuous-time dynamics model `dx/dt = F_psi(x, u, t_in)`.
pub struct NeuralOde {
    net: Mlp,
    solver: Box<dyn Solver + Send + Sync>,
    solver_kind: SolverKind,
    dt: f64,
    state_dim: usize,
    act_dim: usize,
}

impl NeuralOde {
    /// A fresh model: state width `state_dim`, action width `act_dim`,
    /// `hidden` widths of the MLP (the reference: `[64, 64, 64]`), control
    /// interval `dt` seconds. Weights use PyTorch's default `nn.Linear` init.
    pub fn new(
        state_dim: usize,
        act_dim: usize,
        hidden: &[usize],
        dt: f64,
        solver: SolverKind,
        rng: &mut SeedRng,
    ) -> Result<Self> {
        if !(dt > 0.0 && dt.is_finite()) {
            return Err(NlbacError::InvalidArgument(format!(
                "NeuralOde: dt = {dt} must be positive"
            )));
        }
        let mut dims = vec![state_dim + act_dim + 1];
        dims.extend_from_slice(hidden);
        dims.push(state_dim);
        let names: Vec<String> = (0..dims.len() - 1)
            .map(|i| format!("net.{}", 2 * i))
            .collect();
        let names: Vec<&str> = names.iter().map(String::as_str).collect();
        let net = Mlp::new(&names, &dims, Init::TorchDefault, rng)?;
        Ok(Self {
            net,
            solver: solver.solver(),
            solver_kind: solver,
            dt,
            state_dim,
            act_dim,
        })
    }

    /// The vector-field network.
    pub fn net(&self) -> &Mlp {
        &self.net
    }

    /// The solver in use.
    pub fn solver_kind(&self) -> SolverKind {
        self.solver_kind
    }

    /// The control interval, seconds.
    pub fn dt(&self) -> f64 {
        self.dt
    }

    /// `F_psi(x, u, t_in)` `(B, state_dim)`.
    pub fn vector_field(&self, x: &Tensor, u: &Tensor, t_in: &Tensor) -> Result<Tensor> {
        HeldTimeField {
            net: &self.net,
            t_in,
            frozen: false,
        }
        .eval(t_in, x, u)
    }

    /// One control interval: `x (B, n), u (B, m), t_in (B, 1) -> x_hat(t + dt) (B, n)`.
    pub fn predict(&self, x: &Tensor, u: &Tensor, t_in: &Tensor) -> Result<Tensor> {
        self.predict_with(x, u, t_in, false)
    }

    fn predict_with(&self, x: &Tensor, u: &Tensor, t_in: &Tensor, frozen: bool) -> Result<Tensor> {
        let (b, n) = x.dims2()?;
        if n != self.state_dim || u.dims() != [b, self.act_dim] || t_in.dims() != [b, 1] {
            return Err(NlbacError::shape(
                "NeuralOde::predict inputs",
                format!(
                    "x (B, {}), u (B, {}), t (B, 1)",
                    self.state_dim, self.act_dim
                ),
                format!("x {:?}, u {:?}, t {:?}", x.dims(), u.dims(), t_in.dims()),
            ));
        }
        let field = HeldTimeField {
            net: &self.net,
            t_in,
            frozen,
        };
        self.solver.step(&field, t_in, self.dt, x, u)
    }

    /// Multi-step prediction from `x0`, feeding back actions from `policy`.
    ///
    /// `first_action` `(B, m)` is applied at step 0; `policy(j, x_j)` gives the
    /// action at step `j >= 1` from the predicted state `x_j`. `times[j]`
    /// `(B, 1)` is the time input of step `j`; `times.len()` is the horizon.
    /// Returns `([x0, x1, ..., x_H], [a0, ..., a_{H-1}])`. The model's own
    /// parameters are constants here: gradients reach `x0` and the actions,
    /// never the NODE (it is trained by [`NeuralOde::train_step`] alone).
    pub fn rollout(
        &self,
        x0: &Tensor,
        first_action: &Tensor,
        times: &[Tensor],
        policy: &mut dyn FnMut(usize, &Tensor) -> Result<Tensor>,
    ) -> Result<(Vec<Tensor>, Vec<Tensor>)> {
        let mut states = vec![x0.clone()];
        let mut actions = vec![first_action.clone()];
        for (j, t) in times.iter().enumerate() {
            if j > 0 {
                let a = policy(j, &states[j])?;
                actions.push(a);
            }
            let next = self.predict_with(&states[j], &actions[j], t, true)?;
            states.push(next);
        }
        Ok((states, actions))
    }

    /// Mean squared error of one-interval predictions against the observed
    /// next states, on the unscaled state: a scalar tensor.
    pub fn loss(&self, x: &Tensor, u: &Tensor, t_in: &Tensor, x_next: &Tensor) -> Result<Tensor> {
        let pred = self.predict(x, u, t_in)?;
        Ok((pred - x_next)?.sqr()?.mean_all()?)
    }

    /// One full-batch Adam step on [`NeuralOde::loss`]; returns the MSE before the step.
    pub fn train_step(
        &self,
        adam: &mut Adam,
        x: &Tensor,
        u: &Tensor,
        t_in: &Tensor,
        x_next: &Tensor,
    ) -> Result<f32> {
        let loss = self.loss(x, u, t_in, x_next)?;
        let value = loss.to_scalar::<f32>()?;
        if !value.is_finite() {
            return Err(NlbacError::NonFinite(format!("NODE loss = {value}")));
        }
        adam.step(&loss.backward()?)?;
        Ok(value)
    }
}

impl Parameterized for NeuralOde {
    fn named_vars(&self) -> Vec<(String, Var)> {
        self.net.named_vars()
    }
}
