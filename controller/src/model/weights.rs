//! The SSMP weights as stored on disk: safetensors with the tensor names and shapes of candle
//! (and PyTorch) `LSTM` + three `Linear` layers, plus the JSON metadata of [`super::meta`].
//!
//! | tensor | shape | meaning |
//! |---|---|---|
//! | `lstm.weight_ih_l0` | `4j x 13` | input-to-gate weights, gate blocks in `gate_order` |
//! | `lstm.weight_hh_l0` | `4j x j` | hidden-to-gate weights |
//! | `lstm.bias_ih_l0`, `lstm.bias_hh_l0` | `4j` | the two gate biases (summed at load) |
//! | `g.fc1.weight` / `.bias` | `j x (j + 4N)` / `j` | first layer of G on `[F, U_t .. U_t+N-1]` |
//! | `g.fc2.weight` / `.bias` | `j x j` / `j` | second layer |
//! | `g.out.weight` / `.bias` | `3N x j` / `3N` | output: normalised N-step joint-angle change |
//!
//! All tensors are little-endian `F32`. In memory, [`SsmpWeights`] always holds the gates in
//! `i, f, g, o` order; a file with another `gate_order` is permuted on load.

use std::path::{Path, PathBuf};

use safetensors::{Dtype, SafeTensors, tensor::TensorView};

use super::meta::{ModelMeta, gate_permutation};
use super::{CELL_DIM, INPUT_DIM, JOINTS};
use crate::error::Error;
use crate::rng::SplitMix64;

/// Tensor names in the safetensors file.
pub mod names {
    /// LSTM input weights.
    pub const LSTM_W_IH: &str = "lstm.weight_ih_l0";
    /// LSTM recurrent weights.
    pub const LSTM_W_HH: &str = "lstm.weight_hh_l0";
    /// LSTM input bias.
    pub const LSTM_B_IH: &str = "lstm.bias_ih_l0";
    /// LSTM recurrent bias.
    pub const LSTM_B_HH: &str = "lstm.bias_hh_l0";
    /// G first layer weight.
    pub const G1_W: &str = "g.fc1.weight";
    /// G first layer bias.
    pub const G1_B: &str = "g.fc1.bias";
    /// G second layer weight.
    pub const G2_W: &str = "g.fc2.weight";
    /// G second layer bias.
    pub const G2_B: &str = "g.fc2.bias";
    /// G output layer weight.
    pub const G3_W: &str = "g.out.weight";
    /// G output layer bias.
    pub const G3_B: &str = "g.out.bias";
}

/// The SSMP model's parameters in file layout (row-major `out x in`, gates `i, f, g, o`).
#[derive(Clone, Debug, PartialEq)]
pub struct SsmpWeights {
    /// Dimensions, normalisation, provenance.
    pub meta: ModelMeta,
    /// `4j x 13`.
    pub lstm_w_ih: Vec<f32>,
    /// `4j x j`.
    pub lstm_w_hh: Vec<f32>,
    /// `4j`.
    pub lstm_b_ih: Vec<f32>,
    /// `4j`.
    pub lstm_b_hh: Vec<f32>,
    /// `j x (j + 4N)`.
    pub g1_w: Vec<f32>,
    /// `j`.
    pub g1_b: Vec<f32>,
    /// `j x j`.
    pub g2_w: Vec<f32>,
    /// `j`.
    pub g2_b: Vec<f32>,
    /// `3N x j`.
    pub g3_w: Vec<f32>,
    /// `3N`.
    pub g3_b: Vec<f32>,
}

impl SsmpWeights {
    /// Expected `(name, shape)` of every tensor for the metadata's dimensions.
    #[must_use]
    pub fn shapes(meta: &ModelMeta) -> [(&'static str, Vec<usize>); 10] {
        let (j, n) = (meta.hidden, meta.horizon);
        [
            (names::LSTM_W_IH, vec![4 * j, CELL_DIM]),
            (names::LSTM_W_HH, vec![4 * j, j]),
            (names::LSTM_B_IH, vec![4 * j]),
            (names::LSTM_B_HH, vec![4 * j]),
            (names::G1_W, vec![j, j + INPUT_DIM * n]),
            (names::G1_B, vec![j]),
            (names::G2_W, vec![j, j]),
            (names::G2_B, vec![j]),
            (names::G3_W, vec![JOINTS * n, j]),
            (names::G3_B, vec![JOINTS * n]),
        ]
    }

    /// The tensor called `name` (see [`names`]), in file layout with gates `ifgo`.
    #[must_use]
    pub fn tensor(&self, name: &str) -> Option<&[f32]> {
        let names = Self::shapes(&self.meta).map(|(n, _)| n);
        names
            .iter()
            .position(|n| *n == name)
            .map(|i| self.tensors()[i].as_slice())
    }

    fn tensors(&self) -> [&Vec<f32>; 10] {
        [
            &self.lstm_w_ih,
            &self.lstm_w_hh,
            &self.lstm_b_ih,
            &self.lstm_b_hh,
            &self.g1_w,
            &self.g1_b,
            &self.g2_w,
            &self.g2_b,
            &self.g3_w,
            &self.g3_b,
        ]
    }

    /// Random weights with PyTorch's default initialisation (uniform in `+-1/sqrt(fan)`,
    /// `fan = j` for the LSTM, `fan_in` for the linear layers), for tests and benchmarks.
    #[must_use]
    pub fn random(mut meta: ModelMeta, seed: u64) -> Self {
        let mut rng = SplitMix64::new(seed);
        let shapes = Self::shapes(&meta);
        let j = meta.hidden as f32;
        let mut draw = |idx: usize, fan: f32| -> Vec<f32> {
            let len: usize = shapes[idx].1.iter().product();
            let a = 1.0 / fan.sqrt();
            (0..len).map(|_| rng.symmetric(a)).collect()
        };
        let fan_g1 = (meta.hidden + INPUT_DIM * meta.horizon) as f32;
        Self {
            lstm_w_ih: draw(0, j),
            lstm_w_hh: draw(1, j),
            lstm_b_ih: draw(2, j),
            lstm_b_hh: draw(3, j),
            g1_w: draw(4, fan_g1),
            g1_b: draw(5, fan_g1),
            g2_w: draw(6, j),
            g2_b: draw(7, j),
            g3_w: draw(8, j),
            g3_b: draw(9, j),
            meta: {
                meta.gate_order = "ifgo".to_owned();
                meta.provenance.dataset = Some("random".to_owned());
                meta.provenance.seed = Some(seed);
                meta
            },
        }
    }

    /// Parses a safetensors buffer against already-parsed metadata; `path` only labels errors.
    ///
    /// # Errors
    /// [`Error::Model`] naming the tensor for a missing or extra tensor, a wrong dtype or shape,
    /// or a non-finite value; or for invalid metadata.
    pub fn from_safetensors(bytes: &[u8], meta: ModelMeta, path: &Path) -> Result<Self, Error> {
        let err = |message: String| Error::Model {
            path: path.to_path_buf(),
            message,
        };
        meta.validate().map_err(|m| err(format!("metadata: {m}")))?;
        let perm = gate_permutation(&meta.gate_order).map_err(err)?;
        let st = SafeTensors::deserialize(bytes)
            .map_err(|e| err(format!("not a safetensors file: {e}")))?;
        let shapes = Self::shapes(&meta);
        for name in st.names() {
            if !shapes.iter().any(|(n, _)| n == &name) {
                return Err(err(format!("unexpected tensor {name:?}")));
            }
        }
        let mut out: Vec<Vec<f32>> = Vec::with_capacity(shapes.len());
        for (name, shape) in &shapes {
            let t = st
                .tensor(name)
                .map_err(|_| err(format!("missing tensor {name:?}")))?;
            if t.dtype() != Dtype::F32 {
                return Err(err(format!(
                    "tensor {name:?} has dtype {:?}, expected F32",
                    t.dtype()
                )));
            }
            if t.shape() != shape.as_slice() {
                return Err(err(format!(
                    "tensor {name:?} has shape {:?}, expected {shape:?}",
                    t.shape()
                )));
            }
            let v: Vec<f32> = t
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(err(format!("tensor {name:?} element {i} is {}", v[i])));
            }
            out.push(v);
        }
        let mut it = out.into_iter();
        let mut next = || it.next().unwrap_or_default();
        let j = meta.hidden;
        let mut w = Self {
            lstm_w_ih: permute_gates(&next(), j, CELL_DIM, perm),
            lstm_w_hh: permute_gates(&next(), j, j, perm),
            lstm_b_ih: permute_gates(&next(), j, 1, perm),
            lstm_b_hh: permute_gates(&next(), j, 1, perm),
            g1_w: next(),
            g1_b: next(),
            g2_w: next(),
            g2_b: next(),
            g3_w: next(),
            g3_b: next(),
            meta,
        };
        w.meta.gate_order = "ifgo".to_owned();
        Ok(w)
    }

    /// Loads `weights_path` (safetensors) and `meta_path` (JSON).
    ///
    /// # Errors
    /// [`Error::Io`] for unreadable files, [`Error::Model`] naming the file for everything else.
    pub fn load(weights_path: &Path, meta_path: &Path) -> Result<Self, Error> {
        fn io(path: &Path) -> impl FnOnce(std::io::Error) -> Error + '_ {
            move |source| Error::Io {
                path: path.to_path_buf(),
                source,
            }
        }
        let meta_text = std::fs::read_to_string(meta_path).map_err(io(meta_path))?;
        let meta: ModelMeta = serde_json::from_str(&meta_text).map_err(|e| Error::Model {
            path: meta_path.to_path_buf(),
            message: e.to_string(),
        })?;
        meta.validate().map_err(|message| Error::Model {
            path: meta_path.to_path_buf(),
            message,
        })?;
        let bytes = std::fs::read(weights_path).map_err(io(weights_path))?;
        Self::from_safetensors(&bytes, meta, weights_path)
    }

    /// The safetensors encoding of these weights (gate order `ifgo`).
    ///
    /// # Errors
    /// [`Error::Model`] if a tensor's length does not match its shape.
    pub fn to_safetensors(&self) -> Result<Vec<u8>, Error> {
        let err = |message: String| Error::Model {
            path: PathBuf::from("<memory>"),
            message,
        };
        let bytes: Vec<Vec<u8>> = self
            .tensors()
            .iter()
            .map(|t| t.iter().flat_map(|x| x.to_le_bytes()).collect())
            .collect();
        let shapes = Self::shapes(&self.meta);
        let mut views = Vec::with_capacity(shapes.len());
        for ((name, shape), b) in shapes.iter().zip(&bytes) {
            let view = TensorView::new(Dtype::F32, shape.clone(), b)
                .map_err(|e| err(format!("tensor {name:?}: {e}")))?;
            views.push((*name, view));
        }
        safetensors::serialize(views, None).map_err(|e| err(e.to_string()))
    }

    /// Writes the weights and the metadata (gate order `ifgo`).
    ///
    /// # Errors
    /// [`Error::Io`] naming the file that could not be written.
    pub fn save(&self, weights_path: &Path, meta_path: &Path) -> Result<(), Error> {
        let mut meta = self.meta.clone();
        meta.gate_order = "ifgo".to_owned();
        let json = serde_json::to_string_pretty(&meta).map_err(|e| Error::Model {
            path: meta_path.to_path_buf(),
            message: e.to_string(),
        })?;
        let bytes = self.to_safetensors()?;
        std::fs::write(weights_path, bytes).map_err(|source| Error::Io {
            path: weights_path.to_path_buf(),
            source,
        })?;
        std::fs::write(meta_path, json).map_err(|source| Error::Io {
            path: meta_path.to_path_buf(),
            source,
        })
    }

    /// A copy with the gate blocks rearranged into `order` (for writing files that test the
    /// permutation on load). `meta.gate_order` is set accordingly.
    ///
    /// # Errors
    /// If `order` is not a permutation of `"ifgo"`.
    pub fn with_gate_order(&self, order: &str) -> Result<Self, String> {
        let perm = gate_permutation(order)?;
        // Inverse: the internal gate that sits in file block `b`.
        let mut inv = [0usize; 4];
        for (q, &b) in perm.iter().enumerate() {
            inv[b] = q;
        }
        let j = self.meta.hidden;
        let mut w = self.clone();
        w.lstm_w_ih = permute_gates(&self.lstm_w_ih, j, CELL_DIM, inv);
        w.lstm_w_hh = permute_gates(&self.lstm_w_hh, j, j, inv);
        w.lstm_b_ih = permute_gates(&self.lstm_b_ih, j, 1, inv);
        w.lstm_b_hh = permute_gates(&self.lstm_b_hh, j, 1, inv);
        w.meta.gate_order = order.to_owned();
        Ok(w)
    }
}

/// Reorders four `j x cols` gate blocks: block `q` of the result is block `perm[q]` of `src`.
fn permute_gates(src: &[f32], j: usize, cols: usize, perm: [usize; 4]) -> Vec<f32> {
    let block = j * cols;
    let mut out = Vec::with_capacity(src.len());
    for &b in &perm {
        out.extend_from_slice(&src[b * block..(b + 1) * block]);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir() -> PathBuf {
        let d = std::env::temp_dir().join(format!("controller-weights-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn round_trip_and_gate_permutation() {
        let w = SsmpWeights::random(ModelMeta::new(3, 2, 8, 20), 11);
        let d = dir();
        let (wp, mp) = (d.join("rt.safetensors"), d.join("rt.json"));
        w.save(&wp, &mp).unwrap();
        assert_eq!(SsmpWeights::load(&wp, &mp).unwrap(), w);
        // A file in another gate order loads to the same in-memory weights.
        let p = w.with_gate_order("ogif").unwrap();
        assert_ne!(p.lstm_w_ih, w.lstm_w_ih);
        let bytes = p.to_safetensors().unwrap();
        let back = SsmpWeights::from_safetensors(&bytes, p.meta.clone(), &wp).unwrap();
        assert_eq!(back, w);
    }

    #[test]
    fn errors_name_file_and_tensor() {
        let w = SsmpWeights::random(ModelMeta::new(3, 2, 8, 20), 11);
        let path = Path::new("model.safetensors");
        let mut bad = w.clone();
        bad.g2_w[5] = f32::NAN;
        let e = SsmpWeights::from_safetensors(&bad.to_safetensors().unwrap(), w.meta.clone(), path)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("model.safetensors") && e.contains("g.fc2.weight") && e.contains("NaN"),
            "{e}"
        );
        let mut other = w.meta.clone();
        other.hidden = 16;
        let e = SsmpWeights::from_safetensors(&w.to_safetensors().unwrap(), other, path)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("shape") && e.contains("lstm.weight_ih_l0"),
            "{e}"
        );
        let e = SsmpWeights::from_safetensors(b"garbage", w.meta.clone(), path)
            .unwrap_err()
            .to_string();
        assert!(e.contains("not a safetensors"), "{e}");
        let e = SsmpWeights::load(
            Path::new("/nonexistent/w"),
            Path::new("/nonexistent/m.json"),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("/nonexistent/m.json"), "{e}");
    }
}
