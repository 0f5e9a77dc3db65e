//! The network kernels: activations, dense layers, MLPs and the scratch space of a block, working on
//! `L` trajectories stored lane-wise (`v[i][l]` is entry `i` of trajectory `l`). For `L > 1` a layer
//! is a register-blocked product that vectorises over lanes; for `L = 1` a sum of weight columns
//! that vectorises over outputs. Both add the terms in the same order, so a trajectory's result does
//! not depend on the block it was computed in.

use crate::error::{check_shape, Error, Result};
use crate::fastmath;
use crate::simd::simd_dispatch;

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

    /// The name model files use for it (what [`Activation::parse`] reads).
    pub fn name(self) -> &'static str {
        match self {
            Self::Identity => "identity",
            Self::Tanh => "tanh",
            Self::Relu => "relu",
            Self::Elu => "elu",
            Self::Selu => "selu",
        }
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

    /// dy/dx at x, given y = apply(x) (the one-sided slope at a kink: 1 for ReLU at 0).
    #[inline(always)]
    pub(crate) fn slope(self, x: f64, y: f64) -> f64 {
        match self {
            Self::Identity => 1.0,
            Self::Tanh => 1.0 - y * y,
            Self::Relu => {
                if x < 0.0 {
                    0.0
                } else {
                    1.0
                }
            }
            Self::Elu => {
                if x > 0.0 {
                    1.0
                } else {
                    y + 1.0
                }
            }
            Self::Selu => {
                if x > 0.0 {
                    SELU_SCALE
                } else {
                    y + SELU_SCALE * SELU_ALPHA
                }
            }
        }
    }

    #[inline(always)]
    pub(crate) fn apply(self, x: f64) -> f64 {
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
    pub(crate) weight: Vec<f64>,
    pub(crate) weight_t: Vec<f64>,
    pub(crate) bias: Vec<f64>,
    pub(crate) n_in: usize,
    pub(crate) n_out: usize,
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

impl Dense {
    /// W v + b and W tⱼ for one input `v` and directions `t` (each n_in long): sums of the
    /// weight's columns, which vectorise over the outputs.
    pub(crate) fn forward_tangent(&self, v: &[f64], t: &[Vec<f64>]) -> (Vec<f64>, Vec<Vec<f64>>) {
        let product = |x: &[f64], start: &[f64]| {
            let mut out = start.to_vec();
            for (i, xi) in x.iter().enumerate() {
                let column = &self.weight_t[i * self.n_out..(i + 1) * self.n_out];
                for (o, w) in out.iter_mut().zip(column) {
                    *o += w * xi;
                }
            }
            out
        };
        let zero = vec![0.0; self.n_out];
        (
            product(v, &self.bias),
            t.iter().map(|d| product(d, &zero)).collect(),
        )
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
    dense_rows::<L, FMA>(layer, act, input, out, layer.n_out);
}

/// The first `rows` outputs of [`dense`], with the same bits: each output row sums its inputs in
/// the same order whichever rows are computed.
#[inline(always)]
pub(crate) fn dense_rows<const L: usize, const FMA: bool>(
    layer: &Dense,
    act: Activation,
    input: &[[f64; L]],
    out: &mut [[f64; L]],
    rows: usize,
) {
    let (n_in, n_out) = (layer.n_in, rows.min(layer.n_out));
    let input = &input[..n_in];
    let out = &mut out[..n_out];
    if L == 1 {
        for (o, b) in out.iter_mut().zip(&layer.bias) {
            o[0] = *b;
        }
        for (i, x) in input.iter().enumerate() {
            let column = &layer.weight_t[i * layer.n_out..][..n_out];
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

    /// Its layers, first to last.
    pub(crate) fn layers(&self) -> &[Dense] {
        &self.layers
    }

    /// The activation between its layers.
    pub(crate) fn activation(&self) -> Activation {
        self.activation
    }

    pub(crate) fn max_width(&self) -> usize {
        self.layers
            .iter()
            .map(|l| l.n_out.max(l.n_in))
            .max()
            .unwrap_or(0)
    }

    /// The output at one input `v` and its derivatives along the directions `t` (each n_in
    /// long; the results n_out long): forward mode, for Jacobians rather than the hot loop. The
    /// value and each direction go through the one-lane kernel (sums of weight columns, vectorised
    /// over the outputs); the directions drop the bias it adds.
    pub(crate) fn forward_tangent(&self, v: &[f64], t: &[Vec<f64>]) -> (Vec<f64>, Vec<Vec<f64>>) {
        let width = self.max_width();
        let mut vectors: Vec<Workspace<1>> = std::iter::once(v)
            .chain(t.iter().map(Vec::as_slice))
            .map(|x| {
                let mut ws = Workspace::<1>::new(width);
                for (slot, xi) in ws.a.iter_mut().zip(x) {
                    slot[0] = *xi;
                }
                ws
            })
            .collect();
        tangent_pass::<1>(self, &mut vectors);
        let read = |ws: &Workspace<1>| {
            ws.a[..self.n_out()]
                .iter()
                .map(|x| x[0])
                .collect::<Vec<f64>>()
        };
        (read(&vectors[0]), vectors[1..].iter().map(read).collect())
    }

    /// Forward pass from `ws.a[..n_in]`; the result is left in `ws.a[..n_out]`.
    #[inline(always)]
    pub(crate) fn forward<const L: usize, const FMA: bool>(&self, ws: &mut Workspace<L>) {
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

/// One forward-mode pass of `mlp`: `vectors[0].a` holds the value, the others directions (see
/// [`Mlp::forward_tangent`]); the results are left in each `a`.
#[inline(always)]
fn tangent_kernel<const L: usize, const WIDE: bool>(mlp: &Mlp, vectors: &mut [Workspace<L>]) {
    let last = mlp.layers.len() - 1;
    for (i, layer) in mlp.layers.iter().enumerate() {
        for (j, ws) in vectors.iter_mut().enumerate() {
            dense::<L, WIDE>(layer, Activation::Identity, &ws.a, &mut ws.b);
            if j > 0 {
                for (d, bias) in ws.b[..layer.n_out].iter_mut().zip(&layer.bias) {
                    d.iter_mut().for_each(|v| *v -= bias);
                }
            }
        }
        if i < last {
            let (value, directions) = vectors.split_first_mut().expect("the value comes first");
            for o in 0..layer.n_out {
                for l in 0..L {
                    let x = value.b[o][l];
                    let y = mlp.activation.apply(x);
                    let slope = mlp.activation.slope(x, y);
                    value.b[o][l] = y;
                    for ws in directions.iter_mut() {
                        ws.b[o][l] *= slope;
                    }
                }
            }
        }
        for ws in vectors.iter_mut() {
            std::mem::swap(&mut ws.a, &mut ws.b);
        }
    }
}

// `L` is 1 at the one call: the dispatch macro wants a generic parameter to pass on.
simd_dispatch!(tangent_pass, [const L: usize], [L], (mlp: &Mlp, vectors: &mut [Workspace<L>]), tangent_kernel);

/// Scratch space for one block: two ping-pong layer buffers.
pub(crate) struct Workspace<const L: usize> {
    pub(crate) a: Vec<[f64; L]>,
    pub(crate) b: Vec<[f64; L]>,
}

impl<const L: usize> Workspace<L> {
    /// Buffers of `width` lanes each (the widest layer they must hold).
    pub(crate) fn new(width: usize) -> Self {
        Self {
            a: vec![[0.0; L]; width],
            b: vec![[0.0; L]; width],
        }
    }
}
