//! Learned lifted linear models z⁺ = K z + B u and their liftings, evaluated in blocks of lanes.
//!
//! A [`KoopmanModel`] holds exactly what a koopfast model file holds (docs/models.md):
//! - `Rldk`: Φ(x) = [x − x_eq; ψ(x̃) − ψ(x̃_eq); f(x̃) − f(x̃_eq)], x = z[..n] + x_eq, with f a
//!   fixed [`Dictionary`] beside the learned ψ where the model has one;
//! - `Autoencoder`: Φ(x) = enc(x̃) − enc(x̃_eq), x = dec(z)·σ + μ;
//! - `Linear`: Φ(x) = x (DMDc);
//! - `Edmdc`: Φ(x) = [x − x_eq; ψ(x̃) − ψ(x̃_eq)] with a fixed [`Dictionary`] ψ, x = z[..n] + x_eq,
//!
//! with x̃ = (x − μ)/σ and dense layers in torch `nn.Linear` convention (W is `(out, in)`), the
//! activation between layers and none after the last.
//!
//! The lifting and projection work on a block of `L` trajectories stored lane-wise, with the
//! kernels of [`crate::layers`].

use crate::arguments::check_len;
use crate::dictionary::Dictionary;
use crate::error::{check_shape, Error, Result};
use crate::layers::{dense_rows, Activation, Dense, Mlp, Workspace};

/// How states are lifted and read back.
#[derive(Debug, Clone, PartialEq)]
pub enum Lifting {
    /// Φ(x) = x.
    Linear,
    /// Φ(x) = [x − x_eq; ψ(x̃) − ψ(x̃_eq); f(x̃) − f(x̃_eq)], no decoder.
    Rldk {
        /// ψ = [ψ_1; …; ψ_M]: members evaluated one after another on the same input, their outputs
        /// side by side. An ensemble of M networks costs M times one network, where one dense
        /// block-diagonal MLP would cost M² times.
        psi: Vec<Mlp>,
        /// f: fixed features after the learned ones (e.g. random Fourier features), or none.
        fixed: Option<Dictionary>,
    },
    /// Φ(x) = [x − x_eq; ψ(x̃) − ψ(x̃_eq)] with a fixed dictionary ψ (EDMDc), no decoder.
    Edmdc {
        /// n_states → n_lifted − n_states.
        features: Dictionary,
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
    pub(crate) width: usize,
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
        check_len("K", k, k_shape)?;
        check_len("B", b, b_shape)?;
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
            Lifting::Rldk { psi, fixed } => {
                if psi.is_empty() {
                    return Err(Error::value("encoder", "needs at least one member network"));
                }
                for net in psi {
                    expect("encoder input", net.n_in(), n)?;
                }
                if let Some(features) = fixed {
                    expect("fixed features input", features.n_in(), n)?;
                }
                expect(
                    "encoder output (n_lifted - n_states)",
                    psi.iter().map(Mlp::n_out).sum::<usize>()
                        + fixed.as_ref().map_or(0, Dictionary::n_out)
                        + n,
                    p,
                )?;
            }
            Lifting::Edmdc { features } => {
                expect("encoder input", features.n_in(), n)?;
                expect(
                    "encoder output (n_lifted - n_states)",
                    features.n_out() + n,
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
            Lifting::Rldk { psi, fixed } => psi
                .iter()
                .map(Mlp::max_width)
                .max()
                .unwrap_or(0)
                .max(fixed.as_ref().map_or(0, Dictionary::n_out)),
            Lifting::Edmdc { features } => features.n_out(),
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
        let mut ws = model.workspace::<1>();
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

    /// The same model with the constant term `c` `(p)` of its lifted dynamics z⁺ = K z + B u + c
    /// (zero from [`KoopmanModel::new`]): a model fitted in standardised coordinates has one.
    ///
    /// # Errors
    /// [`Error::Shape`] naming `c` unless it has `n_lifted` entries, [`Error::NonFinite`] for NaN/inf.
    pub fn with_offset(mut self, c: &[f64]) -> Result<Self> {
        check_shape("c", &[c.len()], &[Some(self.n_lifted)], &["n_lifted"])?;
        crate::error::check_finite("c", c, &[self.n_lifted])?;
        self.step.bias = c.to_vec();
        Ok(self)
    }

    /// The constant term c `(p)` of the lifted dynamics z⁺ = K z + B u + c.
    pub fn offset(&self) -> &[f64] {
        &self.step.bias
    }

    /// K `(p, p)` and B `(p, m)`, C order: the lifted dynamics z⁺ = K z + B u + c.
    pub fn dynamics(&self) -> (Vec<f64>, Vec<f64>) {
        let (p, m) = (self.n_lifted, self.n_inputs);
        let w = &self.step.weight; // [K B], (p, p + m)
        let k = (0..p)
            .flat_map(|i| w[i * (p + m)..i * (p + m) + p].to_vec())
            .collect();
        let b = (0..p)
            .flat_map(|i| w[i * (p + m) + p..(i + 1) * (p + m)].to_vec())
            .collect();
        (k, b)
    }

    /// Scratch space for lifting and projecting `L` lanes through this model.
    pub(crate) fn workspace<const L: usize>(&self) -> Workspace<L> {
        Workspace::new(self.width)
    }

    /// The raw encoder output at x (no equilibrium shift), into `out[..]`.
    #[inline(always)]
    fn encode<const L: usize, const FMA: bool>(
        &self,
        x: &[[f64; L]],
        out: &mut [[f64; L]],
        ws: &mut Workspace<L>,
    ) {
        let normalise = |ws: &mut Workspace<L>| {
            for s in 0..self.n_states {
                for l in 0..L {
                    ws.a[s][l] = (x[s][l] - self.norm_mean[s]) / self.norm_std[s];
                }
            }
        };
        let (nets, fixed) = match &self.lifting {
            Lifting::Linear => return,
            Lifting::Edmdc { features } => (&[][..], Some(features)),
            Lifting::Rldk { psi, fixed } => (psi.as_slice(), fixed.as_ref()),
            Lifting::Autoencoder { encoder, .. } => (std::slice::from_ref(encoder), None),
        };
        let mut offset = 0;
        for net in nets {
            normalise(ws);
            net.forward::<L, FMA>(ws);
            let k = net.n_out();
            out[offset..offset + k].copy_from_slice(&ws.a[..k]);
            offset += k;
        }
        if let Some(features) = fixed {
            normalise(ws);
            features.forward::<L, FMA>(&ws.a, &mut out[offset..]);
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
            Lifting::Rldk { .. } | Lifting::Edmdc { .. } => {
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
            Lifting::Linear | Lifting::Rldk { .. } | Lifting::Edmdc { .. } => {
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

    /// z_next[..rows] = the first `rows` rows of K zu[..p] + B zu[p..p + m] + c (all p for the whole
    /// lifted state; n where only the state is read back from it).
    #[inline(always)]
    pub(crate) fn advance<const L: usize, const FMA: bool>(
        &self,
        zu: &[[f64; L]],
        z_next: &mut [[f64; L]],
        rows: usize,
    ) {
        dense_rows::<L, FMA>(&self.step, Activation::Identity, zu, z_next, rows);
    }

    /// Φ(x) of one state, for setting up references and gains.
    ///
    /// # Errors
    /// [`Error::Shape`] if `x` does not have `n_states` entries.
    pub fn lift_one(&self, x: &[f64]) -> Result<Vec<f64>> {
        check_shape("x", &[x.len()], &[Some(self.n_states)], &["n_states"])?;
        let mut ws = self.workspace::<1>();
        let xl: Vec<[f64; 1]> = x.iter().map(|v| [*v]).collect();
        let mut z = vec![[0.0; 1]; self.width];
        self.lift::<1, false>(&xl, &mut z, &mut ws);
        Ok(z[..self.n_lifted].iter().map(|v| v[0]).collect())
    }
}

impl KoopmanModel {
    /// How it lifts and reads back states.
    pub fn lifting(&self) -> &Lifting {
        &self.lifting
    }

    /// The normalisation's mean μ `(n,)` (x̃ = (x − μ)/σ).
    pub fn norm_mean(&self) -> &[f64] {
        &self.norm_mean
    }

    /// The normalisation's σ `(n,)`.
    pub fn norm_std(&self) -> &[f64] {
        &self.norm_std
    }

    /// The encoder's raw output at x_eq, which the lifting subtracts.
    pub fn encoded_eq(&self) -> &[f64] {
        &self.encoded_eq
    }

    /// The equilibrium x_eq `(n,)`.
    pub fn x_eq(&self) -> &[f64] {
        &self.x_eq
    }

    /// Whether the state is read back as z[..n] + x_eq (every lifting but the autoencoder's).
    pub fn reads_state(&self) -> bool {
        !matches!(self.lifting, Lifting::Autoencoder { .. })
    }

    /// Φ(x) `(p,)` and its Jacobian dΦ/dx `(p, n)`, C order, propagated exactly through the
    /// networks or the dictionary (forward mode), for linearising the model (not the hot loop).
    ///
    /// # Errors
    /// [`Error::Shape`] if `x` does not have `n_states` entries.
    pub fn lift_jacobian(&self, x: &[f64]) -> Result<(Vec<f64>, Vec<f64>)> {
        let n = self.n_states;
        check_shape("x", &[x.len()], &[Some(n)], &["n_states"])?;
        let x_norm: Vec<f64> = (0..n)
            .map(|i| (x[i] - self.norm_mean[i]) / self.norm_std[i])
            .collect();
        // d x̃ / dxⱼ = eⱼ/σⱼ
        let directions: Vec<Vec<f64>> = (0..n)
            .map(|j| {
                (0..n)
                    .map(|i| if i == j { 1.0 / self.norm_std[i] } else { 0.0 })
                    .collect()
            })
            .collect();
        // Rows of Φ and, per input direction j, the column dΦ/dxⱼ.
        let (mut z, mut columns): (Vec<f64>, Vec<Vec<f64>>) = match &self.lifting {
            Lifting::Autoencoder { .. } => (vec![], vec![vec![]; n]),
            lifting => (
                match lifting {
                    Lifting::Linear => x.to_vec(),
                    _ => (0..n).map(|i| x[i] - self.x_eq[i]).collect(),
                },
                (0..n)
                    .map(|j| (0..n).map(|i| if i == j { 1.0 } else { 0.0 }).collect())
                    .collect(),
            ),
        };
        let mut append = |(value, tangents): (Vec<f64>, Vec<Vec<f64>>)| {
            z.extend(value);
            for (column, t) in columns.iter_mut().zip(tangents) {
                column.extend(t);
            }
        };
        match &self.lifting {
            Lifting::Linear => {}
            Lifting::Rldk { psi, fixed } => {
                for net in psi {
                    append(net.forward_tangent(&x_norm, &directions));
                }
                if let Some(features) = fixed {
                    append(features.forward_tangent(&x_norm, &directions));
                }
            }
            Lifting::Edmdc { features } => append(features.forward_tangent(&x_norm, &directions)),
            Lifting::Autoencoder { encoder, .. } => {
                append(encoder.forward_tangent(&x_norm, &directions));
            }
        }
        let shift = if self.reads_state() { n } else { 0 };
        for (v, e) in z[shift..].iter_mut().zip(&self.encoded_eq) {
            *v -= e;
        }
        let jac = (0..self.n_lifted)
            .flat_map(|i| columns.iter().map(move |c| c[i]))
            .collect::<Vec<f64>>();
        Ok((z, jac))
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
                Lifting::Rldk { psi, fixed: None },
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
            Lifting::Rldk {
                psi: vec![],
                fixed: None,
            },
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
                fixed: None,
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
            Lifting::Rldk {
                psi: vec![psi],
                fixed: None,
            },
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

    /// dΦ/dx against central differences of Φ for every lifting kind and activation.
    #[test]
    fn the_lifting_jacobian_is_the_derivative_of_the_lifting() {
        let centres = [0.7, -1.3, 2.1, 0.4, -0.2, 0.9];
        let liftings = [
            Lifting::Rldk {
                psi: vec![
                    Mlp::new(
                        "a",
                        vec![layer(6, 2, 0.9), layer(3, 6, 0.6)],
                        Activation::Tanh,
                    )
                    .unwrap(),
                    Mlp::new(
                        "b",
                        vec![layer(5, 2, -0.8), layer(3, 5, 1.1)],
                        Activation::Selu,
                    )
                    .unwrap(),
                ],
                fixed: Some(Dictionary::fourier(&centres, &[3, 2], &[0.3, 1.1, 2.9]).unwrap()),
            },
            Lifting::Rldk {
                psi: vec![Mlp::new(
                    "c",
                    vec![layer(7, 2, 0.9), layer(6, 7, 0.6)],
                    Activation::Elu,
                )
                .unwrap()],
                fixed: None,
            },
            Lifting::Edmdc {
                features: Dictionary::fourier(&centres, &[3, 2], &[0.3, 1.1, 2.9]).unwrap(),
            },
            Lifting::Edmdc {
                features: Dictionary::gaussian(&centres, &[3, 2], &[0.5, 1.0, 2.5]).unwrap(),
            },
            Lifting::Edmdc {
                features: Dictionary::thin_plate(&centres, &[3, 2]).unwrap(),
            },
            Lifting::Linear,
        ];
        for lifting in liftings {
            let p = match &lifting {
                Lifting::Rldk { psi, fixed } => {
                    2 + psi.iter().map(Mlp::n_out).sum::<usize>()
                        + fixed.as_ref().map_or(0, Dictionary::n_out)
                }
                Lifting::Edmdc { features } => 2 + features.n_out(),
                _ => 2,
            };
            let model = KoopmanModel::new(
                lifting,
                &vec![0.1; p * p],
                &[p, p],
                &vec![0.5; p],
                &[p, 1],
                &[0.1, 0.2],
                &[0.3, -0.1],
                &[1.5, 0.7],
            )
            .unwrap();
            for x in [[0.4, -1.2], [2.0, 0.3], [-0.7, 0.05]] {
                let (z, jac) = model.lift_jacobian(&x).unwrap();
                for (a, b) in z.iter().zip(model.lift_one(&x).unwrap()) {
                    assert!((a - b).abs() < 1e-12, "{z:?}");
                }
                for j in 0..2 {
                    let h = 1e-6;
                    let (mut hi, mut lo) = (x, x);
                    hi[j] += h;
                    lo[j] -= h;
                    let (zh, zl) = (model.lift_one(&hi).unwrap(), model.lift_one(&lo).unwrap());
                    for i in 0..p {
                        let fd = (zh[i] - zl[i]) / (2.0 * h);
                        assert!(
                            (jac[i * 2 + j] - fd).abs() < 1e-7 * (1.0 + fd.abs()),
                            "row {i}, x {x:?}: {} against {fd}",
                            jac[i * 2 + j]
                        );
                    }
                }
            }
        }
    }

    /// An RLDK with fixed features lifts to its learned part followed by the features' part, each
    /// as the RLDK and the EDMDc model of the same layers lift it.
    #[test]
    fn fixed_features_follow_the_learned_observables() {
        let psi = Mlp::new(
            "a",
            vec![layer(6, 2, 0.9), layer(3, 6, 0.6)],
            Activation::Tanh,
        )
        .unwrap();
        let features = Dictionary::fourier(
            &[0.7, -1.3, 2.1, 0.4, -0.2, 0.9, 1.5, -0.6],
            &[4, 2],
            &[0.3, 1.1, 2.9, 5.0],
        )
        .unwrap();
        let build = |lifting, p: usize| {
            KoopmanModel::new(
                lifting,
                &vec![0.1; p * p],
                &[p, p],
                &vec![0.5; p],
                &[p, 1],
                &[0.1, 0.2],
                &[0.3, -0.1],
                &[1.5, 0.7],
            )
            .unwrap()
        };
        let both = build(
            Lifting::Rldk {
                psi: vec![psi.clone()],
                fixed: Some(features.clone()),
            },
            9,
        );
        let learned = build(
            Lifting::Rldk {
                psi: vec![psi],
                fixed: None,
            },
            5,
        );
        let fixed = build(Lifting::Edmdc { features }, 6);
        for x in [[0.4, -1.2], [2.0, 0.3], [0.1, 0.2]] {
            let want = [
                learned.lift_one(&x).unwrap(),
                fixed.lift_one(&x).unwrap()[2..].to_vec(),
            ]
            .concat();
            assert_eq!(both.lift_one(&x).unwrap(), want);
        }
    }
}
