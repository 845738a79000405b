//! The semantic encoder (the transmitter of SemanticBC), its PPO actor-critic heads, and the
//! transmit chain shared with training: quantiser and power normalisation.
//!
//! Shapes (B = batch, L = `symbols`, the real channel inputs per frame; L/2 complex uses):
//! - trunk: (B, 1, 64, 64) -> 4 x [Conv k4 s2 p1 (no bias) + BN + ReLU], channels
//!   [`ENCODER_CHANNELS`] -> features (B, 64, 4, 4)
//! - actor mean: flatten (B, 1024) -> Linear -> tanh -> (B, L), in [-1, 1] so that the B-bit
//!   quantiser's range covers it; `log_std` (L) is the state-independent log standard
//!   deviation of the Gaussian policy (training samples, deployment takes the mean)
//! - critic (Figure 4): adaptive average pool (B, 64) -> Linear -> ReLU -> Linear -> (B,)
//!
//! The frame on the wire is the quantised mean ([`ipc_types::broadcast::SemanticFrame`]);
//! the receiver power-normalises it (`follower::codec::power_normalise`, the slice form of
//! [`power_normalise`]) before its channel.

use candle_core::{DType, Device, Module, ModuleT, Tensor, D};
use candle_nn::{linear, Init, Linear, VarBuilder, VarMap};
use ipc_types::broadcast::{SemanticFrame, MAX_LEVEL_BITS};
use ipc_types::{GrayImage, IMAGE_SIDE};
use nn::store::{self, StoreError};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Output channels of the four strided convolutions.
pub const ENCODER_CHANNELS: [usize; 4] = [16, 32, 64, 64];
/// Side of the trunk's feature map (64 halved four times).
pub const FEATURE_SIDE: usize = IMAGE_SIDE >> 4;
/// Hidden width of the critic.
pub const CRITIC_HIDDEN: usize = 64;

/// What the encoder's manifest says (the receiver side reads the same two numbers from the
/// frame preamble and from its own manifest).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EncoderManifest {
    /// Real channel inputs per frame (the latent length L; L/2 complex symbols).
    pub symbols: usize,
    /// Bits per quantised value.
    pub bits: u8,
    /// Trunk channels (must equal [`ENCODER_CHANNELS`]).
    pub channels: Vec<usize>,
    /// Training configuration and data seeds (free-form, for reproduction).
    pub training: serde_json::Value,
    /// Final metrics (free-form).
    pub metrics: serde_json::Value,
}

/// The encoder with its policy and value heads.
pub struct Encoder {
    convs: Vec<nn::Conv2d>,
    bns: Vec<nn::BatchNorm>,
    mean: Linear,
    /// Log standard deviation of the Gaussian policy (L).
    pub log_std: Tensor,
    critic_hidden: Linear,
    critic_out: Linear,
    symbols: usize,
}

impl Encoder {
    /// Builds the encoder from `vb` (names `conv<i>`, `bn<i>`, `mean`, `log_std`,
    /// `critic.hidden`, `critic.out`).
    pub fn new(vb: VarBuilder, symbols: usize, initial_log_std: f64) -> candle_core::Result<Self> {
        let cfg = nn::Conv2dConfig {
            padding: 1,
            stride: 2,
            ..Default::default()
        };
        let mut convs = Vec::new();
        let mut bns = Vec::new();
        let mut cin = 1;
        for (i, &c) in ENCODER_CHANNELS.iter().enumerate() {
            convs.push(nn::conv2d_no_bias(
                cin,
                c,
                4,
                cfg,
                vb.pp(format!("conv{i}")),
            )?);
            bns.push(nn::batch_norm(
                c,
                Default::default(),
                vb.pp(format!("bn{i}")),
            )?);
            cin = c;
        }
        let flat = cin * FEATURE_SIDE * FEATURE_SIDE;
        Ok(Self {
            convs,
            bns,
            mean: linear(flat, symbols, vb.pp("mean"))?,
            log_std: vb.get_with_hints(symbols, "log_std", Init::Const(initial_log_std))?,
            critic_hidden: linear(cin, CRITIC_HIDDEN, vb.pp("critic.hidden"))?,
            critic_out: linear(CRITIC_HIDDEN, 1, vb.pp("critic.out"))?,
            symbols,
        })
    }

    /// Real channel inputs per frame.
    pub fn symbols(&self) -> usize {
        self.symbols
    }

    /// The trunk: (B, 1, 64, 64) images (background 1, obstacles 0) -> (B, 64, 4, 4).
    /// `train` selects batch statistics in BatchNorm (and updates the running ones).
    pub fn features(&self, images: &Tensor, train: bool) -> candle_core::Result<Tensor> {
        let mut x = images.clone();
        for (conv, bn) in self.convs.iter().zip(&self.bns) {
            x = nn::ops::relu(&bn.forward_t(&conv.forward(&x)?, train)?)?;
        }
        Ok(x)
    }

    /// The policy mean (B, L) in [-1, 1].
    pub fn mean(&self, features: &Tensor) -> candle_core::Result<Tensor> {
        self.mean.forward(&features.flatten_from(1)?)?.tanh()
    }

    /// The critic's state value (B,).
    pub fn value(&self, features: &Tensor) -> candle_core::Result<Tensor> {
        let pooled = features.mean(D::Minus1)?.mean(D::Minus1)?;
        let h = self.critic_hidden.forward(&pooled)?.relu()?;
        self.critic_out.forward(&h)?.squeeze(1)
    }

    /// Deterministic encoding of one semantic image (deployment: the policy mean).
    pub fn encode(&self, image: &GrayImage) -> candle_core::Result<Vec<f32>> {
        let x = Tensor::from_slice(&image.pixels, (1, 1, image.side, image.side), &Device::Cpu)?;
        self.mean(&self.features(&x, false)?)?.squeeze(0)?.to_vec1()
    }
}

/// The B-bit uniform quantiser over [-1, 1] with a straight-through gradient: the forward
/// value is the nearest level (as [`ipc_types::broadcast::quantise`]), the backward pass is
/// the identity.
pub fn quantise_ste(a: &Tensor, bits: u8) -> candle_core::Result<Tensor> {
    let top = ((1u32 << bits) - 1) as f64;
    let q = ((((a.clamp(-1.0, 1.0)? + 1.0)? * (0.5 * top))?.round()? / (0.5 * top))? - 1.0)?;
    a + (q - a)?.detach()
}

/// Power normalisation per frame: (B, L) -> sqrt(L/2) * s / ||s||, so the L/2 complex
/// symbols have average power 1 (the channel's P = 1). A zero frame stays zero.
pub fn power_normalise(s: &Tensor) -> candle_core::Result<Tensor> {
    let half = (s.dim(D::Minus1)? as f64 / 2.0).sqrt();
    let norm = (s.sqr()?.sum_keepdim(D::Minus1)? + 1e-12)?.sqrt()?;
    s.broadcast_div(&norm)? * half
}

/// A loaded encoder with its manifest.
pub struct LoadedEncoder {
    /// The network.
    pub encoder: Encoder,
    /// Its manifest.
    pub manifest: EncoderManifest,
    /// Its variables.
    pub varmap: VarMap,
}

/// The file stem of the encoder in a codec directory.
pub fn encoder_stem(dir: &Path) -> std::path::PathBuf {
    dir.join("encoder")
}

/// Loads `<dir>/encoder.{safetensors,json}`, checking the manifest against this build.
pub fn load_encoder(dir: &Path) -> Result<LoadedEncoder, StoreError> {
    let stem = encoder_stem(dir);
    let manifest: EncoderManifest = store::read_manifest(&stem)?;
    check_spec(&stem, manifest.symbols, manifest.bits)?;
    if manifest.channels != ENCODER_CHANNELS {
        return Err(store::incompatible(
            &stem,
            format!("channels {:?}", manifest.channels),
            format!("channels {ENCODER_CHANNELS:?}"),
        ));
    }
    let mut varmap = VarMap::new();
    let encoder = Encoder::new(
        VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu),
        manifest.symbols,
        0.0,
    )
    .map_err(|e| store::incompatible(&stem, e.to_string(), "a buildable encoder".into()))?;
    store::load_weights(&mut varmap, &stem)?;
    Ok(LoadedEncoder {
        encoder,
        manifest,
        varmap,
    })
}

/// Checks a codec's frame shape: an even number of values (complex pairs) that fits the
/// wire format, and 1..=16 bits.
pub fn check_spec(stem: &Path, symbols: usize, bits: u8) -> Result<(), StoreError> {
    let ok = symbols >= 2
        && symbols % 2 == 0
        && symbols <= u16::MAX as usize
        && (1..=MAX_LEVEL_BITS).contains(&bits);
    if ok {
        Ok(())
    } else {
        Err(store::incompatible(
            stem,
            format!("{symbols} values of {bits} bits"),
            format!("an even number of values (2..=65534) of 1..={MAX_LEVEL_BITS} bits"),
        ))
    }
}

/// The broadcast scheme of the trained encoder: image -> mean latent -> B-bit frame.
pub struct SemanticScheme {
    encoder: Encoder,
    bits: u8,
}

impl SemanticScheme {
    /// Loads the encoder of the codec directory `dir`.
    pub fn load(dir: &Path) -> Result<Self, StoreError> {
        let l = load_encoder(dir)?;
        Ok(Self {
            encoder: l.encoder,
            bits: l.manifest.bits,
        })
    }

    /// Encodes an image into a frame.
    pub fn frame(&self, image: &GrayImage) -> candle_core::Result<SemanticFrame> {
        Ok(SemanticFrame::from_values(
            &self.encoder.encode(image)?,
            self.bits,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn encoder(symbols: usize) -> (Encoder, VarMap) {
        let vm = VarMap::new();
        let e = Encoder::new(
            VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
            symbols,
            -1.0,
        )
        .unwrap();
        (e, vm)
    }

    #[test]
    fn shapes_and_ranges() {
        let (e, _) = encoder(64);
        let x = Tensor::rand(0f32, 1f32, (3, 1, 64, 64), &Device::Cpu).unwrap();
        let f = e.features(&x, true).unwrap();
        assert_eq!(f.dims(), &[3, 64, 4, 4]);
        let m = e.mean(&f).unwrap();
        assert_eq!(m.dims(), &[3, 64]);
        let v: Vec<Vec<f32>> = m.to_vec2().unwrap();
        assert!(v.iter().flatten().all(|x| x.abs() <= 1.0));
        assert_eq!(e.value(&f).unwrap().dims(), &[3]);
        assert_eq!(e.log_std.dims(), &[64]);
        let img = GrayImage::filled(64, 1.0);
        assert_eq!(e.encode(&img).unwrap().len(), 64);
    }

    #[test]
    fn quantiser_hits_the_wire_levels_with_identity_gradient() {
        let vals = [-1.3f32, -0.5, 0.0, 0.2, 0.999, 1.4, 0.61];
        let a = candle_core::Var::from_slice(&vals, vals.len(), &Device::Cpu).unwrap();
        for bits in [1u8, 2, 4, 8] {
            let q = quantise_ste(a.as_tensor(), bits).unwrap();
            let got: Vec<f32> = q.to_vec1().unwrap();
            let wire = SemanticFrame::from_values(&vals, bits).values();
            for (g, w) in got.iter().zip(&wire) {
                assert!((g - w).abs() < 1e-6, "{bits} bits: {g} vs {w}");
            }
            let levels: std::collections::BTreeSet<i64> =
                got.iter().map(|v| (v * 1e4).round() as i64).collect();
            assert!(levels.len() <= 1 << bits);
            let grads = (q * 3.0).unwrap().sum_all().unwrap().backward().unwrap();
            let g: Vec<f32> = grads.get(a.as_tensor()).unwrap().to_vec1().unwrap();
            assert!(g.iter().all(|x| (x - 3.0).abs() < 1e-6), "{g:?}");
        }
    }

    #[test]
    fn power_normalisation_gives_unit_power_per_complex_symbol() {
        let s = Tensor::new(&[[3f32, 4.0, 0.0, 0.0], [1.0, 1.0, 1.0, 1.0]], &Device::Cpu).unwrap();
        let p = power_normalise(&s).unwrap();
        let rows: Vec<Vec<f32>> = p.to_vec2().unwrap();
        for r in &rows {
            // Two complex symbols: total energy 2.
            let e: f32 = r.iter().map(|x| x * x).sum();
            assert!((e - 2.0).abs() < 1e-5, "{e}");
        }
        assert!((rows[0][0] - 3.0 / 5.0 * 2f32.sqrt()).abs() < 1e-6);
        let zero = power_normalise(&Tensor::zeros((1, 4), DType::F32, &Device::Cpu).unwrap());
        let zero: Vec<Vec<f32>> = zero.unwrap().to_vec2().unwrap();
        assert!(zero[0].iter().all(|v| *v == 0.0));
    }

    #[test]
    fn save_load_round_trip_and_errors() {
        let dir = std::env::temp_dir().join(format!("leader-codec-{}", std::process::id()));
        let (e, vm) = encoder(32);
        let manifest = EncoderManifest {
            symbols: 32,
            bits: 6,
            channels: ENCODER_CHANNELS.to_vec(),
            training: serde_json::Value::Null,
            metrics: serde_json::Value::Null,
        };
        store::save(&vm, &manifest, &encoder_stem(&dir)).unwrap();
        let mut img = GrayImage::filled(64, 1.0);
        img.set(20, 30, 0.0);
        let scheme = SemanticScheme::load(&dir).unwrap();
        let a = SemanticFrame::from_values(&e.encode(&img).unwrap(), 6);
        assert_eq!(scheme.frame(&img).unwrap(), a);
        // A manifest that does not fit this build, a missing directory: clear errors.
        let bad = EncoderManifest {
            symbols: 33,
            ..manifest
        };
        store::save(&vm, &bad, &encoder_stem(&dir)).unwrap();
        let err = SemanticScheme::load(&dir).err().unwrap().to_string();
        assert!(err.contains("33 values"), "{err}");
        let err = SemanticScheme::load(&dir.join("missing"))
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("encoder.json"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
