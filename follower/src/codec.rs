//! The semantic decoder of one receiver and its local loss (the `semantic` receive scheme
//! that wraps it for the follower is [`crate::scheme::SemanticReceiver`]).
//!
//! Shapes (B = batch, L = real channel values per frame):
//! - de-quantisation: (B, L) -> Linear -> ReLU -> (B, 64, 4, 4)
//! - four [ConvTranspose k3 s2 p1 op1 (no bias) + BN + ReLU] blocks, channels
//!   [`DECODER_CHANNELS`]: 4 -> 8 -> 16 -> 32 -> 64 pixels
//! - output: Conv k3 p1 8 -> 1, giving logits; the image is their sigmoid (background 1).
//!
//! Local loss (the paper's Eq. 9): weighted MSE on the sigmoid output, with weight
//! `w_obstacle` where the target is below `threshold` (obstacle) and `w_background`
//! elsewhere, plus `bce_weight` times the mask BCE between the output and the binarised
//! target, in which obstacle pixels weigh `bce_w_obstacle` and background pixels 1.

use candle_core::{DType, Device, Module, ModuleT, Tensor};
use candle_nn::{linear, Linear, VarBuilder, VarMap};
use ipc_types::{GrayImage, IMAGE_SIDE};
use nn::store::{self, StoreError};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Channels of the de-quantised map and of the four transposed-convolution blocks' outputs.
pub const DECODER_CHANNELS: [usize; 5] = [64, 64, 32, 16, 8];
/// Side of the de-quantised map.
pub const MAP_SIDE: usize = IMAGE_SIDE >> 4;

/// The local loss's constants.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DecoderLoss {
    /// Pixels of the target below this are obstacle pixels.
    pub threshold: f64,
    /// Weighted-MSE weight of obstacle pixels.
    pub w_obstacle: f64,
    /// Weighted-MSE weight of background pixels.
    pub w_background: f64,
    /// Weight of the mask BCE term.
    pub bce_weight: f64,
    /// Weight of obstacle pixels inside the mask BCE (background pixels weigh 1). Below 1
    /// the BCE mostly drives the background into the sigmoid's saturation, where channel
    /// noise no longer ripples it, without making obstacle guesses more confident.
    #[serde(default = "unit_weight")]
    pub bce_w_obstacle: f64,
}

fn unit_weight() -> f64 {
    1.0
}

/// What a decoder's manifest says.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DecoderManifest {
    /// Which receiver of the codec this decoder is (0-based).
    pub index: usize,
    /// Decoders trained with the codec (K).
    pub receivers: usize,
    /// Real channel values per frame.
    pub symbols: usize,
    /// Bits per quantised value.
    pub bits: u8,
    /// Channels (must equal [`DECODER_CHANNELS`]).
    pub channels: Vec<usize>,
    /// Training configuration and data seeds (free-form).
    pub training: serde_json::Value,
    /// Final metrics (free-form).
    pub metrics: serde_json::Value,
}

/// One receiver's decoder.
pub struct Decoder {
    dequantise: Linear,
    deconvs: Vec<nn::ConvTranspose2d>,
    bns: Vec<nn::BatchNorm>,
    /// The deconvolutions with the BatchNorms folded in (inference only,
    /// [`Decoder::fold_batch_norm`]).
    folded: Option<Vec<nn::ConvTranspose2d>>,
    out: nn::Conv2d,
    symbols: usize,
}

impl Decoder {
    /// Builds the decoder from `vb` (names `dequantise`, `deconv<i>`, `bn<i>`, `out`).
    pub fn new(vb: VarBuilder, symbols: usize) -> candle_core::Result<Self> {
        let c = DECODER_CHANNELS;
        let cfg = nn::ConvTranspose2dConfig {
            padding: 1,
            output_padding: 1,
            stride: 2,
            dilation: 1,
        };
        let mut deconvs = Vec::new();
        let mut bns = Vec::new();
        for i in 0..4 {
            deconvs.push(nn::conv_transpose2d_no_bias(
                c[i],
                c[i + 1],
                3,
                cfg,
                vb.pp(format!("deconv{i}")),
            )?);
            bns.push(nn::batch_norm(
                c[i + 1],
                Default::default(),
                vb.pp(format!("bn{i}")),
            )?);
        }
        let out_cfg = nn::Conv2dConfig {
            padding: 1,
            ..Default::default()
        };
        Ok(Self {
            dequantise: linear(symbols, c[0] * MAP_SIDE * MAP_SIDE, vb.pp("dequantise"))?,
            deconvs,
            bns,
            folded: None,
            out: nn::conv2d(c[4], 1, 3, out_cfg, vb.pp("out"))?,
            symbols,
        })
    }

    /// Real channel values per frame this decoder reads.
    pub fn symbols(&self) -> usize {
        self.symbols
    }

    /// Folds each BatchNorm (eval mode: y = a x + b per channel) into the deconvolution
    /// before it, for deployment: one pass per layer instead of three. Exact up to float
    /// rounding; training the folded decoder is an error.
    pub fn fold_batch_norm(&mut self) -> candle_core::Result<()> {
        let folded = self
            .deconvs
            .iter()
            .zip(&self.bns)
            .map(|(deconv, bn)| deconv.fold_batch_norm(bn))
            .collect::<candle_core::Result<Vec<_>>>()?;
        self.folded = Some(folded);
        Ok(())
    }

    /// Received values (B, L) -> logits (B, 1, 64, 64). `train` selects batch statistics.
    pub fn forward(&self, received: &Tensor, train: bool) -> candle_core::Result<Tensor> {
        if train && self.folded.is_some() {
            return Err(candle_core::Error::Msg(
                "this decoder was folded for deployment and cannot train".into(),
            ));
        }
        let b = received.dim(0)?;
        let mut x = self.dequantise.forward(received)?.relu()?.reshape((
            b,
            DECODER_CHANNELS[0],
            MAP_SIDE,
            MAP_SIDE,
        ))?;
        match &self.folded {
            Some(folded) => {
                for deconv in folded {
                    x = nn::ops::relu(&deconv.forward(&x)?)?;
                }
            }
            None => {
                for (deconv, bn) in self.deconvs.iter().zip(&self.bns) {
                    x = nn::ops::relu(&bn.forward_t(&deconv.forward(&x)?, train)?)?;
                }
            }
        }
        self.out.forward(&x)
    }

    /// Reconstructs one image from one frame's received values (deployment).
    pub fn reconstruct(&self, received: &[f32]) -> candle_core::Result<GrayImage> {
        let y = Tensor::from_slice(received, (1, received.len()), &Device::Cpu)?;
        let img = candle_nn::ops::sigmoid(&self.forward(&y, false)?)?;
        Ok(GrayImage {
            side: IMAGE_SIDE,
            pixels: img.flatten_all()?.to_vec1()?,
        })
    }
}

/// Numerically stable binary cross-entropy with logits, per element:
/// relu(x) - x t + log(1 + exp(-|x|)).
pub fn bce_with_logits(logits: &Tensor, target: &Tensor) -> candle_core::Result<Tensor> {
    let soft = (logits.abs()?.neg()?.exp()? + 1.0)?.log()?;
    (logits.relu()? - (logits * target)?)? + soft
}

impl DecoderLoss {
    /// The per-pixel weights of the weighted MSE for `target` (B, 1, H, W).
    pub fn weights(&self, target: &Tensor) -> candle_core::Result<Tensor> {
        let obstacle = target.lt(self.threshold)?.to_dtype(DType::F32)?;
        (obstacle * (self.w_obstacle - self.w_background))? + self.w_background
    }

    /// The loss parts (weighted MSE, mask BCE), each averaged over pixels and batch.
    pub fn parts(&self, logits: &Tensor, target: &Tensor) -> candle_core::Result<(Tensor, Tensor)> {
        let pred = candle_nn::ops::sigmoid(logits)?;
        let wmse = ((pred - target)?.sqr()? * self.weights(target)?)?.mean_all()?;
        let mask = target.ge(self.threshold)?.to_dtype(DType::F32)?;
        let class_weight = ((&mask * (1.0 - self.bce_w_obstacle))? + self.bce_w_obstacle)?;
        let bce = (bce_with_logits(logits, &mask)? * class_weight)?.mean_all()?;
        Ok((wmse, bce))
    }

    /// The local loss: weighted MSE + `bce_weight` x mask BCE.
    pub fn loss(&self, logits: &Tensor, target: &Tensor) -> candle_core::Result<Tensor> {
        let (wmse, bce) = self.parts(logits, target)?;
        wmse + (bce * self.bce_weight)?
    }
}

/// The file stem of decoder `index` in a codec directory.
pub fn decoder_stem(dir: &Path, index: usize) -> PathBuf {
    dir.join(format!("decoder-{index}"))
}

/// A loaded decoder with its manifest.
pub struct LoadedDecoder {
    /// The network.
    pub decoder: Decoder,
    /// Its manifest.
    pub manifest: DecoderManifest,
    /// Its variables.
    pub varmap: VarMap,
}

/// Loads `<dir>/decoder-<index>.{safetensors,json}`, checking the manifest.
pub fn load_decoder(dir: &Path, index: usize) -> Result<LoadedDecoder, StoreError> {
    let stem = decoder_stem(dir, index);
    let manifest: DecoderManifest = store::read_manifest(&stem)?;
    if manifest.channels != DECODER_CHANNELS || manifest.index != index {
        return Err(store::incompatible(
            &stem,
            format!(
                "decoder {} with channels {:?}",
                manifest.index, manifest.channels
            ),
            format!("decoder {index} with channels {DECODER_CHANNELS:?}"),
        ));
    }
    let even = manifest.symbols >= 2 && manifest.symbols % 2 == 0;
    if !even || manifest.symbols > u16::MAX as usize || manifest.bits == 0 {
        return Err(store::incompatible(
            &stem,
            format!("{} values of {} bits", manifest.symbols, manifest.bits),
            "an even number of values of at least 1 bit".into(),
        ));
    }
    let mut varmap = VarMap::new();
    let decoder = Decoder::new(
        VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu),
        manifest.symbols,
    )
    .map_err(|e| store::incompatible(&stem, e.to_string(), "a buildable decoder".into()))?;
    store::load_weights(&mut varmap, &stem)?;
    Ok(LoadedDecoder {
        decoder,
        manifest,
        varmap,
    })
}

/// How many decoders a codec directory holds (from decoder 0's manifest).
pub fn receivers(dir: &Path) -> Result<usize, StoreError> {
    let m: DecoderManifest = store::read_manifest(&decoder_stem(dir, 0))?;
    Ok(m.receivers)
}

/// Power normalisation of one frame (pairs of values are one complex symbol of power 1 on
/// average), as the transmitter applies it before the channel. A zero frame stays zero.
pub fn power_normalise(values: &[f32]) -> Vec<f32> {
    let norm = (values.iter().map(|v| (*v as f64).powi(2)).sum::<f64>() + 1e-12).sqrt();
    let half = (values.len() as f64 / 2.0).sqrt();
    values
        .iter()
        .map(|v| (*v as f64 * half / norm) as f32)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decoder(symbols: usize) -> (Decoder, VarMap) {
        let vm = VarMap::new();
        let d = Decoder::new(
            VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
            symbols,
        )
        .unwrap();
        (d, vm)
    }

    #[test]
    fn shapes() {
        let (d, _) = decoder(32);
        let y = Tensor::randn(0f32, 1f32, (3, 32), &Device::Cpu).unwrap();
        assert_eq!(d.forward(&y, true).unwrap().dims(), &[3, 1, 64, 64]);
        let img = d.reconstruct(&[0.1; 32]).unwrap();
        assert_eq!(img.pixels.len(), 64 * 64);
        assert!(img.pixels.iter().all(|p| (0.0..=1.0).contains(p)));
    }

    #[test]
    fn folding_batch_norm_changes_no_reconstruction_and_forbids_training() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/codec/semantic");
        let plain = load_decoder(&dir, 0).unwrap().decoder;
        let mut folded = load_decoder(&dir, 0).unwrap().decoder;
        folded.fold_batch_norm().unwrap();
        let y: Vec<f32> = (0..plain.symbols())
            .map(|k| ((k * 37 % 11) as f32 - 5.0) / 4.0)
            .collect();
        let a = plain.reconstruct(&y).unwrap();
        let b = folded.reconstruct(&y).unwrap();
        let worst = a
            .pixels
            .iter()
            .zip(&b.pixels)
            .map(|(p, q)| (p - q).abs())
            .fold(0.0f32, f32::max);
        assert!(worst < 1e-5, "folded pixels differ by {worst}");
        let t = Tensor::from_slice(&y, (1, y.len()), &Device::Cpu).unwrap();
        let err = folded.forward(&t, true).unwrap_err().to_string();
        assert!(err.contains("folded for deployment"), "{err}");
    }

    #[test]
    fn loss_values_on_tiny_known_inputs() {
        let loss = DecoderLoss {
            threshold: 0.5,
            w_obstacle: 4.0,
            w_background: 1.0,
            bce_weight: 0.5,
            bce_w_obstacle: 1.0,
        };
        // Two pixels: an obstacle (target 0) predicted 0.5, a background pixel (target 1)
        // predicted sigmoid(2).
        let logits = Tensor::new(&[[[[0f32, 2.0]]]], &Device::Cpu).unwrap();
        let target = Tensor::new(&[[[[0f32, 1.0]]]], &Device::Cpu).unwrap();
        let (wmse, bce) = loss.parts(&logits, &target).unwrap();
        let s2 = 1.0 / (1.0 + (-2f64).exp());
        let want_wmse = (4.0 * 0.25 + (1.0 - s2).powi(2)) / 2.0;
        let want_bce = (2f64.ln() + (1.0 + (-2f64).exp()).ln()) / 2.0;
        let got_wmse = wmse.to_scalar::<f32>().unwrap() as f64;
        let got_bce = bce.to_scalar::<f32>().unwrap() as f64;
        assert!(
            (got_wmse - want_wmse).abs() < 1e-6,
            "{got_wmse} {want_wmse}"
        );
        assert!((got_bce - want_bce).abs() < 1e-6, "{got_bce} {want_bce}");
        let total = loss
            .loss(&logits, &target)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap() as f64;
        assert!((total - (want_wmse + 0.5 * want_bce)).abs() < 1e-6);
        // The BCE's class weight scales only the obstacle pixel's term.
        let light = DecoderLoss {
            bce_w_obstacle: 0.25,
            ..loss
        };
        let (_, bce_light) = light.parts(&logits, &target).unwrap();
        let want_light = (0.25 * 2f64.ln() + (1.0 + (-2f64).exp()).ln()) / 2.0;
        let got_light = bce_light.to_scalar::<f32>().unwrap() as f64;
        assert!(
            (got_light - want_light).abs() < 1e-6,
            "{got_light} {want_light}"
        );
        // Stable at extreme logits.
        let big = Tensor::new(&[[[[-200f32, 200.0]]]], &Device::Cpu).unwrap();
        let (_, bce) = loss.parts(&big, &target).unwrap();
        assert!(bce.to_scalar::<f32>().unwrap().abs() < 1e-6);
        let wrong = Tensor::new(&[[[[200f32, -200.0]]]], &Device::Cpu).unwrap();
        let (_, bce) = loss.parts(&wrong, &target).unwrap();
        assert!((bce.to_scalar::<f32>().unwrap() - 200.0).abs() < 1e-3);
    }
}
