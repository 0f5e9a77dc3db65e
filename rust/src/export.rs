//! The numbers a code generator bakes into a controller that runs without koopfast: the model's
//! lifting and a feedback law, as named arrays and a few settings ([`Tables`]). The Python package
//! writes them out as C (`koopfast.export_c`); the arrays are the core's own (the dictionary's
//! layer already in the form its kernel evaluates, the LQR law's weight and bias, the condensed
//! MPC's matrices), so the generated code computes what the core computes.

use crate::dictionary::Dictionary;
use crate::koopman::{KoopmanModel, Lifting};
use crate::law::LinearFeedback;
use crate::layers::{Dense, Mlp};

/// Named float64 arrays (C order, with their shapes) and string settings.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Tables {
    /// (name, shape, values).
    pub arrays: Vec<(String, Vec<usize>, Vec<f64>)>,
    /// (name, value).
    pub settings: Vec<(String, String)>,
}

impl Tables {
    /// Adds the array `name` of `shape`.
    pub fn array(&mut self, name: impl Into<String>, shape: &[usize], values: Vec<f64>) {
        debug_assert_eq!(shape.iter().product::<usize>(), values.len());
        self.arrays.push((name.into(), shape.to_vec(), values));
    }

    /// Adds the setting `name`.
    pub fn setting(&mut self, name: impl Into<String>, value: impl ToString) {
        self.settings.push((name.into(), value.to_string()));
    }

    fn dense(&mut self, prefix: &str, layer: &Dense) {
        self.array(
            format!("{prefix}.weight"),
            &[layer.n_out(), layer.n_in()],
            layer.weight.clone(),
        );
        self.array(
            format!("{prefix}.bias"),
            &[layer.n_out()],
            layer.bias.clone(),
        );
    }

    fn mlp(&mut self, prefix: &str, net: &Mlp) {
        let layers = net.layers();
        self.setting(format!("{prefix}.layers"), layers.len());
        self.setting(format!("{prefix}.activation"), net.activation().name());
        for (i, layer) in layers.iter().enumerate() {
            self.dense(&format!("{prefix}.{i}"), layer);
        }
    }

    fn dictionary(&mut self, prefix: &str, features: &Dictionary) {
        let (layer, map, half_inv_sq) = features.parts();
        self.setting(format!("{prefix}.map"), map);
        self.dense(prefix, layer);
        if let Some(h) = half_inv_sq {
            self.array(format!("{prefix}.half_inv_sq"), &[h.len()], h.to_vec());
        }
    }
}

/// The lifting Φ of `model`: its kind (setting `lifting`: linear, rldk, edmdc, autoencoder), the
/// normalisation, x_eq and the encoder's value at x_eq (`encoded_eq`, subtracted so Φ(x_eq) = 0),
/// the member networks (`net0`, `net1`, …: layers `net0.0.weight`, …) and the fixed dictionary
/// (`dictionary`: its dense layer, its map `cos`, `gaussian` or `thinplate`, and for the Gaussian
/// `dictionary.half_inv_sq`). An autoencoder's decoder is not part of Φ and is left out.
pub fn lifting_tables(model: &KoopmanModel) -> Tables {
    let mut t = Tables::default();
    let n = model.n_states();
    t.setting("n_states", n);
    t.setting("n_inputs", model.n_inputs());
    t.setting("n_lifted", model.n_lifted());
    t.array("x_eq", &[n], model.x_eq().to_vec());
    t.array("norm_mean", &[n], model.norm_mean().to_vec());
    t.array("norm_std", &[n], model.norm_std().to_vec());
    let encoded = model.encoded_eq().to_vec();
    t.array("encoded_eq", &[encoded.len()], encoded);
    let (kind, nets, fixed): (&str, &[Mlp], Option<&Dictionary>) = match model.lifting() {
        Lifting::Linear => ("linear", &[], None),
        Lifting::Rldk { psi, fixed } => ("rldk", psi, fixed.as_ref()),
        Lifting::Edmdc { features } => ("edmdc", &[], Some(features)),
        Lifting::Autoencoder { encoder, .. } => {
            ("autoencoder", std::slice::from_ref(encoder), None)
        }
    };
    t.setting("lifting", kind);
    t.setting("nets", nets.len());
    for (i, net) in nets.iter().enumerate() {
        t.mlp(&format!("net{i}"), net);
    }
    t.setting("dictionary", fixed.is_some());
    if let Some(features) = fixed {
        t.dictionary("dictionary", features);
    }
    t
}

/// The LQR law u = clamp(W Φ(x) + w, u_min, u_max): `weight` (m, p), `bias` (m,) and the bounds
/// (±inf where an input is unbounded).
pub fn linear_law_tables(law: &LinearFeedback) -> Tables {
    let mut t = Tables::default();
    t.dense("law", law.layer());
    let (u_min, u_max) = law.bounds();
    t.array("u_min", &[u_min.len()], u_min.to_vec());
    t.array("u_max", &[u_max.len()], u_max.to_vec());
    t
}
