//! Learned lifted linear models z⁺ = K z + B u and their liftings, evaluated in blocks of lanes.
//!
//! A [`KoopmanModel`] holds exactly what a koopfast model file holds (see the README):
//! - `Rldk`: Φ(x) = [x − x_eq; ψ(x̃) − ψ(x̃_eq)], x = z[..n] + x_eq;
//! - `Autoencoder`: Φ(x) = enc(x̃) − enc(x̃_eq), x = dec(z)·σ + μ;
//! - `Linear`: Φ(x) = x (DMDc),
//!
//! with x̃ = (x − μ)/σ and dense layers in torch `nn.Linear` convention (W is `(out, in)`), the
//! activation between layers and none after the last.
//!
//! Every function here works on a block of `L` trajectories stored lane-wise (`v[i][l]` is entry
//! `i` of trajectory `l`). For `L > 1` a layer is a register-blocked product that vectorises over
//! lanes; for `L = 1` it is a sum of weight columns that vectorises over outputs. Both add the terms
//! in the same order, so a trajectory's result does not depend on the block it was computed in.

use crate::error::{check_shape, Error, Result};
use crate::fastmath;

/// Element-wise nonlinearity between dense layers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    /// y = x.
    Identity,
    /// y = tanh x.
    Tanh,
    /// y = max(x, 0).
    Relu,
    /// y = x for x > 0, eˣ − 1 otherwise.
    Elu,
    /// y = λ·x for x > 0, λα(eˣ − 1) otherwise (torch's constants).
    Selu,
}

const SELU_ALPHA: f64 = 1.673_263_242_354_377_3;
const SELU_SCALE: f64 = 1.050_700_987_355_480_5;

impl Activation {
    /// Parses a name as written in model files (`"tanh"`, `"relu"`, `"elu"`, `"selu"`, `"identity"`).
    ///
    /// # Errors
    /// [`Error::Value`] naming `activation` for an unknown name.
    pub fn parse(name: &str) -> Result<Self> {
        Ok(match name {
            "identity" => Self::Identity,
            "tanh" => Self::Tanh,
            "relu" => Self::Relu,
            "elu" => Self::Elu,
            "selu" => Self::Selu,
            other => {
                return Err(Error::value(
                    "activation",
                    format!("expected one of identity, tanh, relu, elu, selu, got {other:?}"),
                ))
            }
        })
    }

    /// Applies the activation in place; one loop per kind so each vectorises.
    #[inline(always)]
    fn apply_all<const L: usize>(self, values: &mut [[f64; L]]) {
        macro_rules! each {
            ($kind:expr) => {
                for v in values.iter_mut() {
                    for x in v.iter_mut() {
                        *x = $kind.apply(*x);
                    }
                }
            };
        }
        match self {
            Self::Identity => {}
            Self::Tanh => each!(Self::Tanh),
            Self::Relu => each!(Self::Relu),
            Self::Elu => each!(Self::Elu),
            Self::Selu => each!(Self::Selu),
        }
    }

    #[inline(always)]
    fn apply(self, x: f64) -> f64 {
        match self {
            Self::Identity => x,
            Self::Tanh => fastmath::tanh(x),
            // NaN passes through: the comparison is false for NaN.
            Self::Relu => {
                if x < 0.0 {
                    0.0
                } else {
                    x
                }
            }
            Self::Elu => {
                let neg = fastmath::expm1_nonpositive(x);
                if x > 0.0 {
                    x
                } else {
                    neg
                }
            }
            Self::Selu => {
                let neg = SELU_SCALE * SELU_ALPHA * fastmath::expm1_nonpositive(x);
                if x > 0.0 {
                    SELU_SCALE * x
                } else {
                    neg
                }
            }
        }
    }
}

/// y = W x + b with W of shape `(n_out, n_in)`, kept in both row and column order.
#[derive(Debug, Clone, PartialEq)]
pub struct Dense {
    weight: Vec<f64>,
    weight_t: Vec<f64>,
    bias: Vec<f64>,
    n_in: usize,
    n_out: usize,
}

impl Dense {
    /// A layer from a C-order `(n_out, n_in)` weight and an `n_out` bias.
    ///
    /// # Errors
    /// [`Error::Shape`] if the buffers do not match, [`Error::NonFinite`] for NaN/inf entries.
    pub fn new(
        what: &'static str,
        weight: &[f64],
        weight_shape: &[usize],
        bias: &[f64],
    ) -> Result<Self> {
        check_shape(what, weight_shape, &[None, None], &["n_out", "n_in"])?;
        let (n_out, n_in) = (weight_shape[0], weight_shape[1]);
        if weight.len() != n_out * n_in || n_out == 0 || n_in == 0 {
            return Err(Error::value(
                what,
                format!(
                    "weight of shape {weight_shape:?} with {} values",
                    weight.len()
                ),
            ));
        }
        check_shape(what, &[bias.len()], &[Some(n_out)], &["n_out (bias)"])?;
        crate::error::check_finite(what, weight, weight_shape)?;
        crate::error::check_finite(what, bias, &[n_out])?;
        let mut weight_t = vec![0.0; weight.len()];
        for o in 0..n_out {
            for i in 0..n_in {
                weight_t[i * n_out + o] = weight[o * n_in + i];
            }
        }
        Ok(Self {
            weight: weight.to_vec(),
            weight_t,
            bias: bias.to_vec(),
            n_in,
            n_out,
        })
    }

    /// Input width.
    pub fn n_in(&self) -> usize {
        self.n_in
    }

    /// Output width.
    pub fn n_out(&self) -> usize {
        self.n_out
    }
}

#[inline(always)]
pub(crate) fn madd<const FMA: bool>(a: f64, b: f64, c: f64) -> f64 {
    if FMA {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

/// `out[..n_out] = act(W · input[..n_in] + b)` for `L` lanes.
#[inline(always)]
pub(crate) fn dense<const L: usize, const FMA: bool>(
    layer: &Dense,
    act: Activation,
    input: &[[f64; L]],
    out: &mut [[f64; L]],
) {
    let (n_in, n_out) = (layer.n_in, layer.n_out);
    let input = &input[..n_in];
    let out = &mut out[..n_out];
    if L == 1 {
        for (o, b) in out.iter_mut().zip(&layer.bias) {
            o[0] = *b;
        }
        for (i, x) in input.iter().enumerate() {
            let column = &layer.weight_t[i * n_out..(i + 1) * n_out];
            for (o, w) in out.iter_mut().zip(column) {
                o[0] = madd::<FMA>(*w, x[0], o[0]);
            }
        }
    } else {
        // Two outputs at a time: 2·L accumulators stay in registers while the inputs stream by (with
        // more rows LLVM stops promoting the accumulator array to registers and the kernel is 5× slower).
        const ROWS: usize = 2;
        let mut o = 0;
        while o + ROWS <= n_out {
            let mut acc = [[0.0; L]; ROWS];
            for r in 0..ROWS {
                acc[r] = [layer.bias[o + r]; L];
            }
            for (i, x) in input.iter().enumerate() {
                for r in 0..ROWS {
                    let w = layer.weight[(o + r) * n_in + i];
                    for l in 0..L {
                        acc[r][l] = madd::<FMA>(w, x[l], acc[r][l]);
                    }
                }
            }
            out[o..o + ROWS].copy_from_slice(&acc);
            o += ROWS;
        }
        for (r, out_r) in out.iter_mut().enumerate().skip(o) {
            let mut acc = [layer.bias[r]; L];
            for (i, x) in input.iter().enumerate() {
                let w = layer.weight[r * n_in + i];
                for l in 0..L {
                    acc[l] = madd::<FMA>(w, x[l], acc[l]);
                }
            }
            *out_r = acc;
        }
    }
    act.apply_all(out);
}

/// Dense layers with an activation between them (none after the last).
#[derive(Debug, Clone, PartialEq)]
pub struct Mlp {
    layers: Vec<Dense>,
    activation: Activation,
}

impl Mlp {
    /// Chains `layers`; their widths must match.
    ///
    /// # Errors
    /// [`Error::Value`] naming `what` if there are no layers or consecutive widths differ.
    pub fn new(what: &'static str, layers: Vec<Dense>, activation: Activation) -> Result<Self> {
        if layers.is_empty() {
            return Err(Error::value(what, "needs at least one layer"));
        }
        for (i, pair) in layers.windows(2).enumerate() {
            if pair[0].n_out != pair[1].n_in {
                return Err(Error::value(
                    what,
                    format!(
                        "layer {i} has {} outputs but layer {} has {} inputs",
                        pair[0].n_out,
                        i + 1,
                        pair[1].n_in
                    ),
                ));
            }
        }
        Ok(Self { layers, activation })
    }

    /// Input width.
    pub fn n_in(&self) -> usize {
        self.layers[0].n_in
    }

    /// Output width.
    pub fn n_out(&self) -> usize {
        self.layers[self.layers.len() - 1].n_out
    }

    fn max_width(&self) -> usize {
        self.layers
            .iter()
            .map(|l| l.n_out.max(l.n_in))
            .max()
            .unwrap_or(0)
    }

    /// Forward pass from `ws.a[..n_in]`; the result is left in `ws.a[..n_out]`.
    #[inline(always)]
    fn forward<const L: usize, const FMA: bool>(&self, ws: &mut Workspace<L>) {
        let last = self.layers.len() - 1;
        for (i, layer) in self.layers.iter().enumerate() {
            let act = if i < last {
                self.activation
            } else {
                Activation::Identity
            };
            dense::<L, FMA>(layer, act, &ws.a, &mut ws.b);
            std::mem::swap(&mut ws.a, &mut ws.b);
        }
    }
}

/// How states are lifted and read back.
#[derive(Debug, Clone, PartialEq)]
pub enum Lifting {
    /// Φ(x) = x.
    Linear,
    /// Φ(x) = [x − x_eq; ψ(x̃) − ψ(x̃_eq)], no decoder.
    Rldk {
        /// ψ = [ψ_1; …; ψ_M]: members evaluated one after another on the same input, their outputs
        /// side by side (n_states → n_lifted − n_states in all). An ensemble of M networks costs M
        /// times one network, where one dense block-diagonal MLP would cost M² times.
        psi: Vec<Mlp>,
    },
    /// Φ(x) = enc(x̃) − enc(x̃_eq), x = dec(z)·σ + μ.
    Autoencoder {
        /// n_states → n_lifted.
        encoder: Mlp,
        /// n_lifted → n_states.
        decoder: Mlp,
    },
}

/// A learned model z⁺ = K z + B u with its lifting.
#[derive(Debug, Clone, PartialEq)]
pub struct KoopmanModel {
    lifting: Lifting,
    n_states: usize,
    n_inputs: usize,
    n_lifted: usize,
    /// [K B] as one `(n_lifted, n_lifted + n_inputs)` layer with zero bias.
    step: Dense,
    x_eq: Vec<f64>,
    norm_mean: Vec<f64>,
    norm_std: Vec<f64>,
    /// The encoder at the equilibrium, subtracted so that Φ(x_eq) = 0.
    encoded_eq: Vec<f64>,
    width: usize,
}

impl KoopmanModel {
    /// Builds a model from K `(p, p)`, B `(p, m)`, the equilibrium and the normalisation (`n` each).
    ///
    /// # Errors
    /// [`Error::Shape`] / [`Error::Value`] naming the argument when sizes disagree (with each other
    /// or with the lifting), [`Error::NonFinite`] for NaN/inf, `norm_std` entries ≤ 0.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        lifting: Lifting,
        k: &[f64],
        k_shape: &[usize],
        b: &[f64],
        b_shape: &[usize],
        x_eq: &[f64],
        norm_mean: &[f64],
        norm_std: &[f64],
    ) -> Result<Self> {
        let n = x_eq.len();
        if n == 0 {
            return Err(Error::value("x_eq", "needs at least one state"));
        }
        check_shape("norm_mean", &[norm_mean.len()], &[Some(n)], &["n_states"])?;
        check_shape("norm_std", &[norm_std.len()], &[Some(n)], &["n_states"])?;
        check_shape("K", k_shape, &[None, None], &["n_lifted", "n_lifted"])?;
        let p = k_shape[0];
        check_shape("K", k_shape, &[Some(p), Some(p)], &["n_lifted", "n_lifted"])?;
        check_shape("B", b_shape, &[Some(p), None], &["n_lifted", "n_inputs"])?;
        let m = b_shape[1];
        crate::integrate::check_len("K", k, k_shape)?;
        crate::integrate::check_len("B", b, b_shape)?;
        for (what, v) in [
            ("x_eq", x_eq),
            ("norm_mean", norm_mean),
            ("norm_std", norm_std),
        ] {
            crate::error::check_finite(what, v, &[n])?;
        }
        if let Some(s) = norm_std.iter().find(|s| **s <= 0.0) {
            return Err(Error::value("norm_std", format!("must be > 0, got {s}")));
        }
        if m == 0 || p == 0 {
            return Err(Error::value(
                "B",
                format!("needs n_lifted >= 1 and n_inputs >= 1, got shape {b_shape:?}"),
            ));
        }
        let expect = |what: &'static str, got: usize, want: usize| {
            if got == want {
                Ok(())
            } else {
                Err(Error::value(
                    what,
                    format!("has width {got}, expected {want}"),
                ))
            }
        };
        match &lifting {
            Lifting::Linear => expect("K", p, n)?,
            Lifting::Rldk { psi } => {
                if psi.is_empty() {
                    return Err(Error::value("encoder", "needs at least one member network"));
                }
                for net in psi {
                    expect("encoder input", net.n_in(), n)?;
                }
                expect(
                    "encoder output (n_lifted - n_states)",
                    psi.iter().map(Mlp::n_out).sum::<usize>() + n,
                    p,
                )?;
            }
            Lifting::Autoencoder { encoder, decoder } => {
                expect("encoder input", encoder.n_in(), n)?;
                expect("encoder output (n_lifted)", encoder.n_out(), p)?;
                expect("decoder input (n_lifted)", decoder.n_in(), p)?;
                expect("decoder output (n_states)", decoder.n_out(), n)?;
            }
        }
        let mut kb = Vec::with_capacity(p * (p + m));
        for r in 0..p {
            kb.extend_from_slice(&k[r * p..(r + 1) * p]);
            kb.extend_from_slice(&b[r * m..(r + 1) * m]);
        }
        let step = Dense::new("K", &kb, &[p, p + m], &vec![0.0; p]).map_err(|e| match e {
            Error::NonFinite { .. } => Error::value("K/B", "contain NaN or inf"),
            other => other,
        })?;
        let width = match &lifting {
            Lifting::Linear => 0,
            Lifting::Rldk { psi } => psi.iter().map(Mlp::max_width).max().unwrap_or(0),
            Lifting::Autoencoder { encoder, decoder } => {
                encoder.max_width().max(decoder.max_width())
            }
        }
        .max(p + m)
        .max(n);
        let mut model = Self {
            lifting,
            n_states: n,
            n_inputs: m,
            n_lifted: p,
            step,
            x_eq: x_eq.to_vec(),
            norm_mean: norm_mean.to_vec(),
            norm_std: norm_std.to_vec(),
            encoded_eq: vec![],
            width,
        };
        let mut ws = Workspace::<1>::new(&model);
        let mut encoded = vec![[0.0; 1]; model.width];
        let x_eq_lanes: Vec<[f64; 1]> = model.x_eq.iter().map(|v| [*v]).collect();
        model.encode::<1, false>(&x_eq_lanes, &mut encoded, &mut ws);
        model.encoded_eq = encoded.iter().map(|v| v[0]).collect();
        Ok(model)
    }

    /// State dimension n.
    pub fn n_states(&self) -> usize {
        self.n_states
    }

    /// Input dimension m.
    pub fn n_inputs(&self) -> usize {
        self.n_inputs
    }

    /// Lifted dimension p.
    pub fn n_lifted(&self) -> usize {
        self.n_lifted
    }

    /// Length of the lane buffers a block needs: the widest layer, p + m, and n.
    pub(crate) fn buffer_width(&self) -> usize {
        self.width
    }

    /// The raw encoder output at x (no equilibrium shift), into `out[..]`.
    #[inline(always)]
    fn encode<const L: usize, const FMA: bool>(
        &self,
        x: &[[f64; L]],
        out: &mut [[f64; L]],
        ws: &mut Workspace<L>,
    ) {
        let nets = match &self.lifting {
            Lifting::Linear => return,
            Lifting::Rldk { psi } => psi.as_slice(),
            Lifting::Autoencoder { encoder, .. } => std::slice::from_ref(encoder),
        };
        let mut offset = 0;
        for net in nets {
            for s in 0..self.n_states {
                for l in 0..L {
                    ws.a[s][l] = (x[s][l] - self.norm_mean[s]) / self.norm_std[s];
                }
            }
            net.forward::<L, FMA>(ws);
            let k = net.n_out();
            out[offset..offset + k].copy_from_slice(&ws.a[..k]);
            offset += k;
        }
    }

    /// z[..p] = Φ(x).
    #[inline(always)]
    pub(crate) fn lift<const L: usize, const FMA: bool>(
        &self,
        x: &[[f64; L]],
        z: &mut [[f64; L]],
        ws: &mut Workspace<L>,
    ) {
        let n = self.n_states;
        match &self.lifting {
            Lifting::Linear => z[..n].copy_from_slice(&x[..n]),
            Lifting::Rldk { .. } => {
                for s in 0..n {
                    for l in 0..L {
                        z[s][l] = x[s][l] - self.x_eq[s];
                    }
                }
                self.encode::<L, FMA>(x, &mut z[n..], ws);
                for (zi, e) in z[n..self.n_lifted].iter_mut().zip(&self.encoded_eq) {
                    for v in zi.iter_mut() {
                        *v -= e;
                    }
                }
            }
            Lifting::Autoencoder { .. } => {
                self.encode::<L, FMA>(x, z, ws);
                for (zi, e) in z[..self.n_lifted].iter_mut().zip(&self.encoded_eq) {
                    for v in zi.iter_mut() {
                        *v -= e;
                    }
                }
            }
        }
    }

    /// x[..n] = the state read from z[..p].
    #[inline(always)]
    pub(crate) fn project<const L: usize, const FMA: bool>(
        &self,
        z: &[[f64; L]],
        x: &mut [[f64; L]],
        ws: &mut Workspace<L>,
    ) {
        let n = self.n_states;
        match &self.lifting {
            Lifting::Linear | Lifting::Rldk { .. } => {
                for s in 0..n {
                    for l in 0..L {
                        x[s][l] = z[s][l] + self.x_eq[s];
                    }
                }
            }
            Lifting::Autoencoder { decoder, .. } => {
                ws.a[..self.n_lifted].copy_from_slice(&z[..self.n_lifted]);
                decoder.forward::<L, FMA>(ws);
                for s in 0..n {
                    for l in 0..L {
                        x[s][l] = ws.a[s][l] * self.norm_std[s] + self.norm_mean[s];
                    }
                }
            }
        }
    }

    /// z_next[..p] = K zu[..p] + B zu[p..p + m].
    #[inline(always)]
    pub(crate) fn advance<const L: usize, const FMA: bool>(
        &self,
        zu: &[[f64; L]],
        z_next: &mut [[f64; L]],
    ) {
        dense::<L, FMA>(&self.step, Activation::Identity, zu, z_next);
    }

    /// Φ(x) of one state, for setting up references and gains.
    ///
    /// # Errors
    /// [`Error::Shape`] if `x` does not have `n_states` entries.
    pub fn lift_one(&self, x: &[f64]) -> Result<Vec<f64>> {
        check_shape("x", &[x.len()], &[Some(self.n_states)], &["n_states"])?;
        let mut ws = Workspace::<1>::new(self);
        let xl: Vec<[f64; 1]> = x.iter().map(|v| [*v]).collect();
        let mut z = vec![[0.0; 1]; self.width];
        self.lift::<1, false>(&xl, &mut z, &mut ws);
        Ok(z[..self.n_lifted].iter().map(|v| v[0]).collect())
    }
}

/// Scratch space for one block: two ping-pong layer buffers.
pub(crate) struct Workspace<const L: usize> {
    a: Vec<[f64; L]>,
    b: Vec<[f64; L]>,
}

impl<const L: usize> Workspace<L> {
    pub(crate) fn new(model: &KoopmanModel) -> Self {
        Self {
            a: vec![[0.0; L]; model.width],
            b: vec![[0.0; L]; model.width],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn layer(n_out: usize, n_in: usize, scale: f64) -> Dense {
        let w: Vec<f64> = (0..n_out * n_in)
            .map(|i| scale * ((i as f64 * 0.37).sin()))
            .collect();
        let b: Vec<f64> = (0..n_out).map(|i| 0.1 * (i as f64).cos()).collect();
        Dense::new("layer", &w, &[n_out, n_in], &b).unwrap()
    }

    fn mlp_reference(layers: &[Dense], act: Activation, x: &[f64]) -> Vec<f64> {
        let mut v = x.to_vec();
        for (i, l) in layers.iter().enumerate() {
            let mut y: Vec<f64> = l.bias.clone();
            for (o, yo) in y.iter_mut().enumerate() {
                for (j, xj) in v.iter().enumerate() {
                    *yo += l.weight[o * l.n_in + j] * xj;
                }
            }
            if i + 1 < layers.len() {
                y = y.into_iter().map(|a| act.apply(a)).collect();
            }
            v = y;
        }
        v
    }

    #[test]
    fn one_lane_and_many_lanes_agree_bit_for_bit() {
        for act in [
            Activation::Tanh,
            Activation::Selu,
            Activation::Relu,
            Activation::Elu,
            Activation::Identity,
        ] {
            let layers = vec![layer(7, 2, 0.9), layer(5, 7, 0.7), layer(3, 5, 0.5)];
            let mlp = Mlp::new("mlp", layers.clone(), act).unwrap();
            let mut ws1 = Workspace::<1> {
                a: vec![[0.0; 1]; 8],
                b: vec![[0.0; 1]; 8],
            };
            let mut ws8 = Workspace::<8> {
                a: vec![[0.0; 8]; 8],
                b: vec![[0.0; 8]; 8],
            };
            for l in 0..8 {
                ws8.a[0][l] = l as f64 * 0.3 - 1.0;
                ws8.a[1][l] = 0.5 - l as f64 * 0.2;
            }
            mlp.forward::<8, false>(&mut ws8);
            for l in 0..8 {
                let x = [l as f64 * 0.3 - 1.0, 0.5 - l as f64 * 0.2];
                ws1.a[0][0] = x[0];
                ws1.a[1][0] = x[1];
                mlp.forward::<1, false>(&mut ws1);
                let want = mlp_reference(&layers, act, &x);
                for o in 0..3 {
                    assert_eq!(ws1.a[o][0].to_bits(), ws8.a[o][l].to_bits(), "{act:?}");
                    assert!(
                        (ws1.a[o][0] - want[o]).abs() < 1e-14,
                        "{act:?}: {} vs {}",
                        ws1.a[o][0],
                        want[o]
                    );
                }
            }
        }
    }

    /// Two members evaluated one after another lift exactly as one dense MLP whose layers are the
    /// members' stacked (first layer) and block-diagonal (later layers).
    #[test]
    fn members_lift_as_their_block_diagonal_network() {
        let (a, b) = (
            [layer(5, 2, 0.9), layer(3, 5, 0.6)],
            [layer(5, 2, -0.4), layer(3, 5, 1.1)],
        );
        let mut w0 = a[0].weight.clone();
        w0.extend_from_slice(&b[0].weight);
        let mut w1 = vec![0.0; 6 * 10];
        for r in 0..3 {
            for c in 0..5 {
                w1[r * 10 + c] = a[1].weight[r * 5 + c];
                w1[(r + 3) * 10 + 5 + c] = b[1].weight[r * 5 + c];
            }
        }
        let bias = |l0: &Dense, l1: &Dense| [l0.bias.clone(), l1.bias.clone()].concat();
        let dense = Mlp::new(
            "encoder",
            vec![
                Dense::new("l0", &w0, &[10, 2], &bias(&a[0], &b[0])).unwrap(),
                Dense::new("l1", &w1, &[6, 10], &bias(&a[1], &b[1])).unwrap(),
            ],
            Activation::Tanh,
        )
        .unwrap();
        let members = vec![
            Mlp::new("a", a.to_vec(), Activation::Tanh).unwrap(),
            Mlp::new("b", b.to_vec(), Activation::Tanh).unwrap(),
        ];
        let p = 8;
        let k: Vec<f64> = (0..p * p).map(|i| (i as f64 * 0.1).sin()).collect();
        let build = |psi| {
            KoopmanModel::new(
                Lifting::Rldk { psi },
                &k,
                &[p, p],
                &[0.5; 8],
                &[p, 1],
                &[0.1, 0.2],
                &[0.3, -0.1],
                &[1.5, 0.7],
            )
            .unwrap()
        };
        let (stacked, blocks) = (build(vec![dense]), build(members));
        for x in [[0.4, -1.2], [2.0, 0.3], [-0.7, 0.0]] {
            let (want, got) = (stacked.lift_one(&x).unwrap(), blocks.lift_one(&x).unwrap());
            for (w, g) in want.iter().zip(&got) {
                assert!(
                    (w - g).abs() <= 1e-15 * w.abs().max(1.0),
                    "{want:?} vs {got:?}"
                );
            }
        }
        let err = KoopmanModel::new(
            Lifting::Rldk { psi: vec![] },
            &k,
            &[p, p],
            &[0.5; 8],
            &[p, 1],
            &[0.0; 2],
            &[0.0; 2],
            &[1.0; 2],
        )
        .unwrap_err();
        assert!(err.to_string().contains("member"), "{err}");
    }

    #[test]
    fn equilibrium_lifts_to_zero_and_sizes_are_checked() {
        let psi = Mlp::new(
            "encoder",
            vec![layer(6, 2, 1.0), layer(3, 6, 1.0)],
            Activation::Tanh,
        )
        .unwrap();
        let k = vec![0.0; 25];
        let b = vec![1.0; 5];
        let x_eq = [0.3, -0.2];
        let model = KoopmanModel::new(
            Lifting::Rldk {
                psi: vec![psi.clone()],
            },
            &k,
            &[5, 5],
            &b,
            &[5, 1],
            &x_eq,
            &[0.0, 0.0],
            &[1.0, 2.0],
        )
        .unwrap();
        assert!(model.lift_one(&x_eq).unwrap().iter().all(|v| *v == 0.0));
        let err = KoopmanModel::new(
            Lifting::Rldk { psi: vec![psi] },
            &k[..16],
            &[4, 4],
            &b[..4],
            &[4, 1],
            &x_eq,
            &[0.0; 2],
            &[1.0; 2],
        )
        .unwrap_err();
        assert!(err.to_string().contains("encoder output"), "{err}");
        assert!(Activation::parse("gelu")
            .unwrap_err()
            .to_string()
            .contains("activation"));
        let err = Mlp::new(
            "decoder",
            vec![layer(6, 2, 1.0), layer(3, 5, 1.0)],
            Activation::Tanh,
        )
        .unwrap_err();
        assert!(err.to_string().contains("decoder"), "{err}");
    }
}
