//! Fixed dictionaries of EDMDc models: ψ(x̃) of a normalised state, evaluated on `L` lanes.
//!
//! - [`Dictionary::fourier`]: random Fourier features ψ_j = cos(w_j · x̃ + b_j);
//! - [`Dictionary::gaussian`]: Gaussian radial basis functions ψ_j = exp(−‖x̃ − c_j‖² / (2 ℓ_j²));
//! - [`Dictionary::thin_plate`]: thin-plate splines ψ_j = r_j² ln r_j, r_j = ‖x̃ − c_j‖ (the
//!   lifting of Korda & Mezić 2018).
//!
//! Each is one dense layer followed by an element-wise map, so they share the MLP kernels: the
//! Gaussian is written as exp(c_j·x̃/ℓ_j² − ‖c_j‖²/(2ℓ_j²) − ‖x̃‖²/(2ℓ_j²)), a dense layer minus a
//! per-lane term, and the thin plate's r_j² as −2c_j·x̃ + ‖c_j‖² + ‖x̃‖².

use crate::error::{Error, Result};
use crate::fastmath;
use crate::layers::{dense, Activation, Dense};

/// The element-wise map after the dictionary's dense layer.
#[derive(Debug, Clone, PartialEq)]
enum FeatureMap {
    Cos,
    /// 1/(2 ℓ_j²) per feature.
    Gaussian {
        half_inv_sq: Vec<f64>,
    },
    /// ½ s ln s of s = r², the layer giving s − ‖x̃‖².
    ThinPlate,
}

/// ‖x‖² per lane.
#[inline(always)]
fn squared_norm<const L: usize>(x: &[[f64; L]]) -> [f64; L] {
    let mut norm = [0.0; L];
    for xi in x {
        for l in 0..L {
            norm[l] += xi[l] * xi[l];
        }
    }
    norm
}

/// A fixed dictionary ψ: n_states → n_features.
#[derive(Debug, Clone, PartialEq)]
pub struct Dictionary {
    layer: Dense,
    map: FeatureMap,
}

impl Dictionary {
    /// ψ_j(x̃) = cos(w_j · x̃ + b_j) with frequencies `weight` `(k, n)` and phases `bias` `(k,)`.
    ///
    /// # Errors
    /// As [`Dense::new`], naming `encoder`.
    pub fn fourier(weight: &[f64], shape: &[usize], bias: &[f64]) -> Result<Self> {
        Ok(Self {
            layer: Dense::new("encoder", weight, shape, bias)?,
            map: FeatureMap::Cos,
        })
    }

    /// ψ_j(x̃) = exp(−‖x̃ − c_j‖² / (2 ℓ_j²)) with centres `centres` `(k, n)` and widths `widths` `(k,)`.
    ///
    /// # Errors
    /// As [`Dense::new`], naming `encoder`; [`Error::Value`] for a width that is not > 0.
    pub fn gaussian(centres: &[f64], shape: &[usize], widths: &[f64]) -> Result<Self> {
        let probe = Dense::new("encoder", centres, shape, widths)?;
        if let Some(w) = widths.iter().find(|w| !(**w > 0.0)) {
            return Err(Error::value(
                "encoder",
                format!("Gaussian widths (the layer's bias) must be > 0, got {w}"),
            ));
        }
        let (k, n) = (probe.n_out(), probe.n_in());
        let half_inv_sq: Vec<f64> = widths.iter().map(|l| 0.5 / (l * l)).collect();
        let mut weight = vec![0.0; k * n];
        let mut bias = vec![0.0; k];
        for j in 0..k {
            let c = &centres[j * n..(j + 1) * n];
            for i in 0..n {
                weight[j * n + i] = 2.0 * half_inv_sq[j] * c[i];
            }
            bias[j] = -half_inv_sq[j] * c.iter().map(|v| v * v).sum::<f64>();
        }
        Ok(Self {
            layer: Dense::new("encoder", &weight, shape, &bias)?,
            map: FeatureMap::Gaussian { half_inv_sq },
        })
    }

    /// ψ_j(x̃) = r_j² ln r_j, r_j = ‖x̃ − c_j‖ (0 at r_j = 0), with centres `centres` `(k, n)`.
    ///
    /// # Errors
    /// As [`Dense::new`], naming `encoder`.
    pub fn thin_plate(centres: &[f64], shape: &[usize]) -> Result<Self> {
        let probe = Dense::new(
            "encoder",
            centres,
            shape,
            &vec![0.0; shape.first().copied().unwrap_or(0)],
        )?;
        let (k, n) = (probe.n_out(), probe.n_in());
        let weight: Vec<f64> = centres.iter().map(|c| -2.0 * c).collect();
        let bias: Vec<f64> = (0..k)
            .map(|j| centres[j * n..(j + 1) * n].iter().map(|v| v * v).sum())
            .collect();
        Ok(Self {
            layer: Dense::new("encoder", &weight, shape, &bias)?,
            map: FeatureMap::ThinPlate,
        })
    }

    /// Input width n.
    pub fn n_in(&self) -> usize {
        self.layer.n_in()
    }

    /// Its dense layer (in the form [`Dictionary::forward`] evaluates), the name of the map after
    /// it (`cos`, `gaussian`, `thinplate`) and the Gaussian's 1/(2 ℓ_j²).
    pub(crate) fn parts(&self) -> (&Dense, &'static str, Option<&[f64]>) {
        match &self.map {
            FeatureMap::Cos => (&self.layer, "cos", None),
            FeatureMap::Gaussian { half_inv_sq } => (&self.layer, "gaussian", Some(half_inv_sq)),
            FeatureMap::ThinPlate => (&self.layer, "thinplate", None),
        }
    }

    /// Number of features k.
    pub fn n_out(&self) -> usize {
        self.layer.n_out()
    }

    /// `out[..k] = ψ(x̃[..n])` for `L` lanes.
    #[inline(always)]
    pub(crate) fn forward<const L: usize, const FMA: bool>(
        &self,
        x: &[[f64; L]],
        out: &mut [[f64; L]],
    ) {
        dense::<L, FMA>(&self.layer, Activation::Identity, x, out);
        let out = &mut out[..self.n_out()];
        match &self.map {
            FeatureMap::Cos => {
                for v in out.iter_mut() {
                    for a in v.iter_mut() {
                        *a += std::f64::consts::FRAC_PI_2;
                    }
                    *v = fastmath::sin_lanes(v);
                }
            }
            FeatureMap::Gaussian { half_inv_sq } => {
                let norm = squared_norm(&x[..self.n_in()]);
                for (v, h) in out.iter_mut().zip(half_inv_sq) {
                    for l in 0..L {
                        // ≤ 0 exactly; the clamp only removes rounding above 0 (NaN passes through).
                        let e = v[l] - h * norm[l];
                        let e = if e > 0.0 { 0.0 } else { e };
                        v[l] = fastmath::expm1_nonpositive(e) + 1.0;
                    }
                }
            }
            FeatureMap::ThinPlate => {
                let norm = squared_norm(&x[..self.n_in()]);
                for v in out.iter_mut() {
                    for l in 0..L {
                        v[l] = thin_plate(v[l] + norm[l]);
                    }
                }
            }
        }
    }
}

/// ½ s ln s of a squared distance s (0 for s <= 0, where rounding put a coincident point).
#[inline(always)]
fn thin_plate(s: f64) -> f64 {
    if s > 0.0 {
        0.5 * s * s.ln()
    } else {
        0.0
    }
}

impl Dictionary {
    /// ψ at one normalised input `x` and its derivatives along the directions `t` (each n long;
    /// the results k features long), as [`crate::layers::Mlp::forward_tangent`].
    pub(crate) fn forward_tangent(&self, x: &[f64], t: &[Vec<f64>]) -> (Vec<f64>, Vec<Vec<f64>>) {
        let xl: Vec<[f64; 1]> = x.iter().map(|v| [*v]).collect();
        let mut out = vec![[0.0; 1]; self.n_out()];
        self.forward::<1, false>(&xl, &mut out);
        let psi: Vec<f64> = out.iter().map(|v| v[0]).collect();
        let (pre, mut dt) = self.layer.forward_tangent(x, t);
        for (d, dir) in dt.iter_mut().zip(t) {
            match &self.map {
                // d cos(s) = −sin(s) ds
                FeatureMap::Cos => d.iter_mut().zip(&pre).for_each(|(d, s)| *d *= -s.sin()),
                // d exp(s − h‖x‖²) = ψ (ds − 2h xᵀdx)
                FeatureMap::Gaussian { half_inv_sq } => {
                    let x_dx: f64 = x.iter().zip(dir).map(|(a, b)| a * b).sum();
                    for (j, d) in d.iter_mut().enumerate() {
                        *d = psi[j] * (*d - 2.0 * half_inv_sq[j] * x_dx);
                    }
                }
                // d(½ s ln s) = ½(ln s + 1) ds, ds = (−2c + 2x)·dx
                FeatureMap::ThinPlate => {
                    let norm: f64 = x.iter().map(|v| v * v).sum();
                    let x_dx: f64 = x.iter().zip(dir).map(|(a, b)| a * b).sum();
                    for (j, d) in d.iter_mut().enumerate() {
                        let s = pre[j] + norm;
                        *d = if s > 0.0 {
                            0.5 * (s.ln() + 1.0) * (*d + 2.0 * x_dx)
                        } else {
                            0.0
                        };
                    }
                }
            }
        }
        (psi, dt)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn features(d: &Dictionary, x: &[f64]) -> Vec<f64> {
        let xl: Vec<[f64; 1]> = x.iter().map(|v| [*v]).collect();
        let mut out = vec![[0.0; 1]; d.n_out()];
        d.forward::<1, false>(&xl, &mut out);
        out.iter().map(|v| v[0]).collect()
    }

    #[test]
    fn features_match_their_definitions() {
        let w = [0.7, -1.3, 2.1, 0.4, -0.2, 0.9];
        let b = [0.3, 1.1, 2.9];
        let x = [0.8, -0.45];
        let fourier = Dictionary::fourier(&w, &[3, 2], &b).unwrap();
        for (j, got) in features(&fourier, &x).iter().enumerate() {
            let want = (w[2 * j] * x[0] + w[2 * j + 1] * x[1] + b[j]).cos();
            assert!((got - want).abs() < 1e-14, "{got} vs {want}");
        }
        let widths = [0.5, 1.0, 2.5];
        let gaussian = Dictionary::gaussian(&w, &[3, 2], &widths).unwrap();
        for (j, got) in features(&gaussian, &x).iter().enumerate() {
            let d2 = (x[0] - w[2 * j]).powi(2) + (x[1] - w[2 * j + 1]).powi(2);
            let want = (-d2 / (2.0 * widths[j] * widths[j])).exp();
            assert!((got - want).abs() < 1e-14, "{got} vs {want}");
        }
        assert_eq!(features(&gaussian, &[0.7, -1.3])[0], 1.0);
        let plate = Dictionary::thin_plate(&w, &[3, 2]).unwrap();
        for (j, got) in features(&plate, &x).iter().enumerate() {
            let r = ((x[0] - w[2 * j]).powi(2) + (x[1] - w[2 * j + 1]).powi(2)).sqrt();
            let want = r * r * r.ln();
            assert!((got - want).abs() < 1e-13, "{got} vs {want}");
        }
        assert_eq!(features(&plate, &[0.7, -1.3])[0], 0.0);
        let err = Dictionary::gaussian(&w, &[3, 2], &[1.0, 0.0, 1.0]).unwrap_err();
        assert!(err.to_string().contains("widths"), "{err}");
    }
}
