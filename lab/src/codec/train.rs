//! `swarm train codec`: the semantic broadcast codec (Section 3.1), one shared encoder and K
//! receiver decoders.
//!
//! Two methods share the architecture, data and channels:
//! - `ppo` (SemanticBC): alternating, per batch: every decoder takes a local step on its
//!   loss (Eq. 9) with the encoder fixed, then the encoder takes one PPO step: reward per
//!   image = mean SSIM over the decoders of the *sampled* action, advantage = reward - V
//!   (single step, gamma 0), clipped surrogate + value MSE + `aux_weight` x the decoders'
//!   mean loss through the channel (straight-through quantiser). The decoders' local step
//!   and the auxiliary term see the policy's *mean*, the action deployed: exploration noise
//!   is the PPO term's business only, so the decoders are not trained on a noisier code than
//!   the one they will receive (measured: training them on samples cost 0.01-0.03 SSIM).
//! - `mse` (the "w/t MSE" baseline): encoder and decoders end to end on plain MSE through
//!   the same differentiable channel, no RL.
//!
//! One model serves the whole SNR axis and both channels: every image is sent over AWGN or
//! Rayleigh block fading (each with probability 1/2), and every receiver draws its own SNR
//! uniformly from `snr_range_db`.

use crate::csv::{append_row, Fixed};
use crate::progress::Progress;
use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor, Var, D};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use follower::channel::Channel;
use follower::codec::{Decoder, DecoderLoss, DecoderManifest, DECODER_CHANNELS};
use ipc_types::config::{ChannelKind, Layout};
use ipc_types::{GrayImage, SwarmConfig, IMAGE_SIDE};
use leader::codec::{power_normalise, quantise_ste, Encoder, EncoderManifest, ENCODER_CHANNELS};
use leader::preprocess::semantic_image;
use rand::{Rng, RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;
use world::Scenario;

const PIXELS: usize = IMAGE_SIDE * IMAGE_SIDE;
const LN_2PI: f64 = 1.837_877_066_409_345_3;

/// How the codec is trained.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// SemanticBC: alternating decoder steps and PPO encoder steps.
    Ppo,
    /// The "w/t MSE" baseline: end to end on plain MSE.
    Mse,
}

impl Method {
    /// The name used in paths and CSVs.
    pub fn name(self) -> &'static str {
        match self {
            Self::Ppo => "semantic",
            Self::Mse => "mse",
        }
    }
}

/// Everything `swarm train codec` needs; dumped into every manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CodecTrainConfig {
    /// Training method.
    pub method: Method,
    /// Real channel values per frame (L; L/2 complex channel uses).
    pub symbols: usize,
    /// Bits per quantised value.
    pub bits: u8,
    /// Receivers (decoders), K.
    pub receivers: usize,
    /// Images per batch.
    pub batch: usize,
    /// Epochs.
    pub epochs: usize,
    /// Batches per epoch.
    pub batches_per_epoch: usize,
    /// Training images (scenario seeds `data_seed ..`).
    pub train_images: usize,
    /// Images in each held-out block: validation (the seeds right after the training ones;
    /// the per-epoch SSIM reads its first `eval_images`, and recipe trials compared on it)
    /// and test (the block after it; only `swarm eval codec` scores it).
    pub test_images: usize,
    /// First scenario seed of the dataset.
    pub data_seed: u64,
    /// Seed of initialisation, batch order, channels and policy sampling.
    pub seed: u64,
    /// Encoder learning rate (AdamW).
    pub lr_encoder: f64,
    /// Decoder learning rate (AdamW).
    pub lr_decoder: f64,
    /// Local decoder steps per batch.
    pub decoder_steps: usize,
    /// The decoders' local loss.
    pub loss: DecoderLoss,
    /// Weight of the decoder-side supervised term in the encoder's loss.
    pub aux_weight: f64,
    /// Weight of the value loss.
    pub value_weight: f64,
    /// PPO clip range.
    pub clip: f64,
    /// Initial log standard deviation of the encoder's Gaussian policy.
    pub initial_log_std: f64,
    /// Bounds of the log standard deviation.
    pub log_std_range: [f64; 2],
    /// Antithetic exploration: every image is sent twice, as mean + sigma eps and mean -
    /// sigma eps, over the same channel noise. The critic's value cancels between the two
    /// in the mean's gradient, which leaves (r+ - r-) eps / sigma: far less variance than
    /// reward - V alone, where V cannot tell images apart to the third decimal.
    #[serde(default)]
    pub antithetic: bool,
    /// SNR groups of the advantage normalisation (1: the whole batch, whose spread the SNR
    /// draw dominates, so low-SNR pairs, whose rewards differ least, hand their share of
    /// the gradient to the high-SNR ones; see [`normalise_advantages`]). Measured with
    /// G = 4 (`swarm eval codec`, 100 test images per point): PPO - MSE SSIM at Rayleigh
    /// -8 / -6 / -4 dB -0.019 / -0.019 / -0.011 against -0.013 / -0.005 / -0.009 with G = 1,
    /// AWGN -8 / -6 dB -0.007 / -0.002 against -0.009 / -0.006: evening out the SNR groups
    /// does not close the low-SNR gap (Rayleigh gets worse), so G = 1 stays.
    #[serde(default = "one_group")]
    pub advantage_groups: usize,
    /// Training SNRs are uniform in this range (dB).
    pub snr_range_db: [f64; 2],
    /// Probability that an image goes over Rayleigh fading instead of AWGN.
    pub rayleigh_fraction: f64,
    /// Share of dataset images whose obstacles form a wall (the layout `swarm eval
    /// formation` and the demo fly) instead of the scattered layout. 0 in manifests from
    /// before the option: those codecs never saw a wall, and at 0 dB their reconstructions
    /// blurred a wall's 4.4 px-spaced pieces into a bar the detector then split wrongly
    /// (walls at AWGN 0 dB: detector mAP@0.5 0.924 with such a codec, 0.987 with 0.25).
    #[serde(default)]
    pub wall_fraction: f64,
    /// Gradient norm clip.
    pub max_grad_norm: f64,
    /// SNRs (AWGN) of the per-epoch validation SSIM.
    pub eval_snrs_db: Vec<f64>,
    /// Validation images of the per-epoch evaluation.
    pub eval_images: usize,
}

fn one_group() -> usize {
    1
}

impl Default for CodecTrainConfig {
    fn default() -> Self {
        Self {
            method: Method::Ppo,
            symbols: 512,
            bits: 8,
            receivers: 3,
            batch: 32,
            epochs: 20,
            batches_per_epoch: 200,
            train_images: 20_000,
            test_images: 1_000,
            data_seed: 5_000_000,
            seed: 1,
            lr_encoder: 1e-3,
            lr_decoder: 1e-3,
            decoder_steps: 1,
            loss: DecoderLoss {
                threshold: 0.5,
                w_obstacle: 0.9,
                w_background: 1.0,
                bce_weight: 0.05,
                bce_w_obstacle: 0.1,
            },
            aux_weight: 3e6,
            value_weight: 0.5,
            clip: 0.2,
            initial_log_std: -2.3,
            log_std_range: [-4.6, -2.3],
            antithetic: true,
            advantage_groups: 1,
            snr_range_db: [-8.0, 16.0],
            rayleigh_fraction: 0.5,
            wall_fraction: 0.25,
            max_grad_norm: 10.0,
            eval_snrs_db: vec![-2.0, 4.0, 10.0],
            eval_images: 200,
        }
    }
}

impl CodecTrainConfig {
    /// Checks values a run cannot start with, naming the field.
    pub fn validate(&self) -> Result<()> {
        leader::codec::check_spec(Path::new("--symbols/--bits"), self.symbols, self.bits)?;
        let l = &self.loss;
        let checks: [(&str, bool); 11] = [
            ("receivers", self.receivers >= 1),
            (
                "loss weights (--w-obstacle, --bce-weight, --bce-w-obstacle)",
                [l.w_obstacle, l.w_background, l.bce_weight, l.bce_w_obstacle]
                    .iter()
                    .all(|w| w.is_finite() && *w >= 0.0)
                    && l.w_obstacle + l.w_background > 0.0,
            ),
            ("batch", self.batch >= 2),
            ("epochs", self.epochs >= 1),
            ("batches_per_epoch", self.batches_per_epoch >= 1),
            ("train_images", self.train_images >= self.batch),
            (
                "test_images",
                self.test_images >= 1 && self.eval_images <= self.test_images,
            ),
            (
                "snr_range_db",
                self.snr_range_db[0] <= self.snr_range_db[1]
                    && self.snr_range_db.iter().all(|v| v.is_finite()),
            ),
            (
                "rayleigh_fraction",
                (0.0..=1.0).contains(&self.rayleigh_fraction),
            ),
            ("wall_fraction", (0.0..=1.0).contains(&self.wall_fraction)),
            (
                "lr",
                self.lr_encoder > 0.0 && self.lr_decoder > 0.0 && self.decoder_steps >= 1,
            ),
        ];
        for (name, ok) in checks {
            if !ok {
                bail!("codec training: invalid {name} in {self:?}");
            }
        }
        Ok(())
    }

    /// The CBR: complex channel uses per source pixel.
    pub fn cbr(&self) -> f64 {
        (self.symbols / 2) as f64 / PIXELS as f64
    }
}

/// The semantic image of scenario `seed` (obstacles and the followers' start positions, as
/// the leader's camera would see them at tick 0). With probability `wall_fraction`, drawn
/// from the seed, the obstacles form a wall (at most the config's obstacle count, as in
/// the detector's scenes); otherwise the config's layout, so a fraction of 0 gives the
/// images of codecs trained before walls were part of the dataset.
pub fn dataset_image(cfg: &SwarmConfig, seed: u64, wall_fraction: f64) -> Result<GrayImage> {
    let n = 3 + (seed % 6) as usize;
    let sc = match dataset_layout(seed, wall_fraction) {
        Some(layout) => {
            Scenario::generate_layout(cfg, seed, n, n.min(cfg.scenario.n_obstacles), layout)?
        }
        None => Scenario::generate(cfg, seed, n)?,
    };
    let cam = leader::broadcaster::camera(cfg);
    let (obstacles, followers) = crate::render::scenario_discs(cfg, &sc);
    Ok(semantic_image(&cam.render(&obstacles, &followers)))
}

/// `Some(Layout::Wall)` for the share `wall_fraction` of seeds drawn as walls, `None`
/// (the config's layout) for the others.
fn dataset_layout(seed: u64, wall_fraction: f64) -> Option<Layout> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xC0DE_3A11);
    (wall_fraction > 0.0 && rng.random::<f64>() < wall_fraction).then_some(Layout::Wall)
}

/// Images of consecutive scenario seeds, stored 1 byte per pixel (the semantic image is
/// binary).
pub struct ImageSet {
    /// First seed.
    pub first_seed: u64,
    side: usize,
    pixels: Vec<u8>,
}

impl ImageSet {
    /// Renders `count` images from seed `first_seed` on, a share `wall_fraction` of them
    /// walls (see [`dataset_image`]).
    pub fn render(
        cfg: &SwarmConfig,
        first_seed: u64,
        count: usize,
        wall_fraction: f64,
    ) -> Result<Self> {
        let mut pixels = Vec::with_capacity(count * PIXELS);
        for k in 0..count as u64 {
            let img = dataset_image(cfg, first_seed + k, wall_fraction)?;
            pixels.extend(img.pixels.iter().map(|p| (*p >= 0.5) as u8));
        }
        Ok(Self {
            first_seed,
            side: IMAGE_SIDE,
            pixels,
        })
    }

    /// Number of images.
    pub fn len(&self) -> usize {
        self.pixels.len() / PIXELS
    }

    /// Whether there is no image.
    pub fn is_empty(&self) -> bool {
        self.pixels.is_empty()
    }

    /// Image `i` as floats (background 1, obstacles 0).
    pub fn image(&self, i: usize) -> GrayImage {
        GrayImage {
            side: self.side,
            pixels: self.pixels[i * PIXELS..(i + 1) * PIXELS]
                .iter()
                .map(|p| *p as f32)
                .collect(),
        }
    }

    /// Images `idx` as a (B, 1, 64, 64) tensor.
    pub fn batch(&self, idx: &[usize]) -> candle_core::Result<Tensor> {
        let mut v = Vec::with_capacity(idx.len() * PIXELS);
        for &i in idx {
            v.extend(
                self.pixels[i * PIXELS..(i + 1) * PIXELS]
                    .iter()
                    .map(|p| *p as f32),
            );
        }
        Tensor::from_vec(v, (idx.len(), 1, self.side, self.side), &Device::Cpu)
    }
}

/// The codec being trained: encoder and decoders with their variables.
pub struct Codec {
    /// Encoder variables.
    pub enc_vm: VarMap,
    /// The encoder.
    pub encoder: Encoder,
    /// Decoder variables, one map per decoder.
    pub dec_vms: Vec<VarMap>,
    /// The decoders.
    pub decoders: Vec<Decoder>,
}

impl Codec {
    /// A fresh codec (candle-nn's default initialisation; the CPU generator cannot be
    /// seeded, so the weights are then redrawn from `seed`).
    pub fn new(tc: &CodecTrainConfig, seed: u64) -> Result<Self> {
        let enc_vm = VarMap::new();
        let encoder = Encoder::new(
            VarBuilder::from_varmap(&enc_vm, DType::F32, &Device::Cpu),
            tc.symbols,
            tc.initial_log_std,
        )?;
        let mut dec_vms = Vec::new();
        let mut decoders = Vec::new();
        for _ in 0..tc.receivers {
            let vm = VarMap::new();
            decoders.push(Decoder::new(
                VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
                tc.symbols,
            )?);
            dec_vms.push(vm);
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        for vm in std::iter::once(&enc_vm).chain(&dec_vms) {
            reinit(vm, &mut rng)?;
        }
        Ok(Self {
            enc_vm,
            encoder,
            dec_vms,
            decoders,
        })
    }

    /// Loads a codec directory written by [`save`] (for evaluation or fine-tuning).
    pub fn load(dir: &Path) -> Result<(Self, EncoderManifest)> {
        let l = leader::codec::load_encoder(dir)?;
        let k = follower::codec::receivers(dir)?;
        let mut dec_vms = Vec::new();
        let mut decoders = Vec::new();
        for i in 0..k {
            let d = follower::codec::load_decoder(dir, i)?;
            decoders.push(d.decoder);
            dec_vms.push(d.varmap);
        }
        Ok((
            Self {
                enc_vm: l.varmap,
                encoder: l.encoder,
                dec_vms,
                decoders,
            },
            l.manifest,
        ))
    }
}

/// Redraws every weight of `vm` from `rng` with candle-nn's default scales (Kaiming-uniform
/// style bound 1/sqrt(fan_in) for weights); BatchNorm scales, shifts, running statistics
/// and `log_std` keep their constructor values.
fn reinit(vm: &VarMap, rng: &mut ChaCha8Rng) -> candle_core::Result<()> {
    let data = vm.data().lock().expect("varmap lock");
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in names {
        let var = &data[name];
        let dims = var.dims().to_vec();
        let is_weight = name.ends_with(".weight") && dims.len() >= 2;
        let is_bias = name.ends_with(".bias") && !name.contains("bn");
        if !(is_weight || is_bias) {
            continue;
        }
        // Fan-in as PyTorch computes it, from dims 1.. of the weight: in * k * k for (out,
        // in, k, k) convolutions and (out, in) linears; transposed convolutions store (in,
        // out, k, k), so theirs is out * k * k. A bias uses its layer's weight.
        let fan_in = if is_weight {
            dims[1..].iter().product::<usize>()
        } else {
            data.get(&name.replace(".bias", ".weight"))
                .map(|w| w.dims()[1..].iter().product::<usize>())
                .unwrap_or(dims[0])
        };
        let bound = 1.0 / (fan_in.max(1) as f64).sqrt();
        let n: usize = dims.iter().product();
        let v: Vec<f32> = (0..n)
            .map(|_| rng.random_range(-bound..bound) as f32)
            .collect();
        var.set(&Tensor::from_vec(v, dims, &Device::Cpu)?)?;
    }
    Ok(())
}

/// The transmitted frames (B, L) of the encoder's latent `a`: quantised (straight-through)
/// and power-normalised.
pub fn transmit(a: &Tensor, bits: u8) -> candle_core::Result<Tensor> {
    power_normalise(&quantise_ste(a, bits)?)
}

/// Normalised advantages. `adv` holds `pairs` rows per image (row `p * b + i` is sample `p`
/// of image `i`), `mean_snr[i]` is image `i`'s mean receiver SNR. All rows are centred and
/// divided by their spread R (plain batch normalisation, `groups` <= 1); with G >= 2 the
/// images are also ranked by SNR and split into G contiguous groups whose rows are centred
/// on the group's mean and whose spread is evened out: a group's deviations are scaled by
/// D / d_g, d_g its rms half difference (r+ - r-) / 2 (the part of the advantage the mean's
/// gradient keeps; the shared part cancels between + and -), D the batch's. The total push
/// stays that of batch normalisation; every SNR group gets the same share of it however
/// small its rewards' differences are. Without pairs, d_g and D are the rows' spreads.
pub fn normalise_advantages(
    adv: &[f32],
    mean_snr: &[f64],
    pairs: usize,
    groups: usize,
) -> Vec<f32> {
    let b = mean_snr.len();
    assert_eq!(adv.len(), b * pairs, "one advantage per image and sample");
    let rms = |v: &mut dyn Iterator<Item = f32>| {
        let (sum, n) = v.fold((0f32, 0usize), |(s, n), x| (s + x * x, n + 1));
        (sum / n.max(1) as f32).sqrt() + 1e-9
    };
    let centred = |rows: &[usize]| {
        let m = rows.iter().map(|&r| adv[r]).sum::<f32>() / rows.len() as f32;
        rows.iter().map(|&r| adv[r] - m).collect::<Vec<f32>>()
    };
    // Spread that the gradient sees, over some images.
    let pushed = |images: &[usize], rows: &[usize]| {
        if pairs == 2 {
            rms(&mut images.iter().map(|&i| 0.5 * (adv[i] - adv[b + i])))
        } else {
            rms(&mut centred(rows).into_iter())
        }
    };
    let rows_of = |images: &[usize]| -> Vec<usize> {
        (0..pairs)
            .flat_map(|p| images.iter().map(move |&i| p * b + i))
            .collect()
    };
    let mut order: Vec<usize> = (0..b).collect();
    order.sort_by(|&x, &y| mean_snr[x].total_cmp(&mean_snr[y]));
    let all_rows = rows_of(&order);
    let batch_spread = rms(&mut centred(&all_rows).into_iter());
    let batch_pushed = pushed(&order, &all_rows);
    let groups = groups.clamp(1, b);
    let mut out = vec![0f32; adv.len()];
    for g in 0..groups {
        let images = &order[g * b / groups..(g + 1) * b / groups];
        let rows = rows_of(images);
        let scale = if groups == 1 {
            1.0
        } else {
            batch_pushed / pushed(images, &rows)
        };
        for (&r, d) in rows.iter().zip(centred(&rows)) {
            out[r] = d * scale / batch_spread;
        }
    }
    out
}

/// Draws each image's equalised channel noise: `kinds[i]` at `snrs[i]` dB.
pub fn draw_noise(
    kinds: &[ChannelKind],
    snrs: &[f64],
    symbols: usize,
    rng: &mut ChaCha8Rng,
) -> candle_core::Result<Tensor> {
    let mut v = Vec::with_capacity(kinds.len() * symbols);
    for (k, s) in kinds.iter().zip(snrs) {
        let mut ch = Channel::new(*k, *s, rng.next_u64());
        v.extend(ch.equalised_noise_real(symbols));
    }
    Tensor::from_vec(v, (kinds.len(), symbols), &Device::Cpu)
}

/// SSIM of every image of a batch against its target (both (B, 1, 64, 64), data range 1).
pub fn batch_ssim(pred: &Tensor, target: &Tensor) -> Result<Vec<f64>> {
    let p: Vec<f32> = pred.flatten_all()?.to_vec1()?;
    let t: Vec<f32> = target.flatten_all()?.to_vec1()?;
    Ok(nn::metrics::ssim_batch(&p, &t, IMAGE_SIDE, 1.0)?)
}

/// Log-density of `a` under the diagonal Gaussian (mean, exp(log_std)), per row (B,).
pub fn gaussian_log_prob(
    a: &Tensor,
    mean: &Tensor,
    log_std: &Tensor,
) -> candle_core::Result<Tensor> {
    let l = a.dim(D::Minus1)? as f64;
    let z = (a - mean)?.broadcast_div(&log_std.exp()?.unsqueeze(0)?)?;
    (z.sqr()?.sum(D::Minus1)? * -0.5)?.broadcast_sub(&log_std.sum_all()?)? - l * 0.5 * LN_2PI
}

fn adamw(vars: Vec<Var>, lr: f64) -> candle_core::Result<AdamW> {
    AdamW::new(
        vars,
        ParamsAdamW {
            lr,
            weight_decay: 0.0,
            ..Default::default()
        },
    )
}

/// One epoch's record.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct EpochRow {
    /// Epoch (1-based).
    pub epoch: usize,
    /// Batches so far.
    pub batches: usize,
    /// Mean encoder reward (mean SSIM over decoders) over the epoch, all images.
    pub reward: f64,
    /// The same over images sent over AWGN.
    pub reward_awgn: f64,
    /// The same over images sent over Rayleigh fading.
    pub reward_rayleigh: f64,
    /// Mean decoder loss over the epoch and the decoders.
    pub decoder_loss: f64,
    /// PPO surrogate loss (0 for `mse`).
    pub policy_loss: f64,
    /// Value loss (0 for `mse`).
    pub value_loss: f64,
    /// Mean standard deviation of the encoder's policy.
    pub policy_std: f64,
    /// Wall time of the epoch (s).
    pub seconds: f64,
    /// Validation SSIM (mean over decoders) at each `eval_snrs_db` over AWGN, ';'-separated.
    pub val_ssim: String,
}

/// Files of a training run.
pub struct RunPaths {
    /// The run's work directory (checkpoint, per-epoch CSV).
    pub work: PathBuf,
    /// Where the final model goes.
    pub out: PathBuf,
}

impl RunPaths {
    fn checkpoint(&self) -> PathBuf {
        self.work.join("checkpoint")
    }
    /// The per-epoch CSV.
    pub fn csv(&self) -> PathBuf {
        self.work.join("epochs.csv")
    }
}

#[derive(Debug, Serialize, Deserialize)]
struct CheckpointState {
    config: CodecTrainConfig,
    epochs_done: usize,
}

/// What every codec manifest says of how its weights were chosen (`training.selection`).
pub const CODEC_SELECTION: &str = "no checkpoint choice: the last epoch is shipped; the \
     recipe (docs/experiments/codec.md) was chosen on validation_seeds (the per-epoch \
     validation SSIM and the evaluations of earlier trials); only `swarm eval codec` scores \
     test_seeds";

/// Writes the codec as `<dir>/encoder` and `<dir>/decoder-<k>` with manifests.
pub fn save(
    codec: &Codec,
    tc: &CodecTrainConfig,
    dir: &Path,
    metrics: &serde_json::Value,
) -> Result<()> {
    let held_out = (
        tc.data_seed + tc.train_images as u64,
        tc.data_seed + (tc.train_images + tc.test_images) as u64,
    );
    let training = serde_json::json!({
        "config": tc,
        "cbr": tc.cbr(),
        "train_seeds": [tc.data_seed, tc.data_seed + tc.train_images as u64],
        "validation_seeds": [held_out.0, held_out.1],
        "test_seeds": [held_out.1, held_out.1 + tc.test_images as u64],
        "selection": CODEC_SELECTION,
        "command": "swarm train codec",
    });
    nn::store::save(
        &codec.enc_vm,
        &EncoderManifest {
            symbols: tc.symbols,
            bits: tc.bits,
            channels: ENCODER_CHANNELS.to_vec(),
            training: training.clone(),
            metrics: metrics.clone(),
        },
        &leader::codec::encoder_stem(dir),
    )?;
    for (i, vm) in codec.dec_vms.iter().enumerate() {
        nn::store::save(
            vm,
            &DecoderManifest {
                index: i,
                receivers: codec.decoders.len(),
                symbols: tc.symbols,
                bits: tc.bits,
                channels: DECODER_CHANNELS.to_vec(),
                training: training.clone(),
                metrics: metrics.clone(),
            },
            &follower::codec::decoder_stem(dir, i),
        )?;
    }
    Ok(())
}

/// Reconstructions of `images` by every decoder over `kind` at `snr_db`; the noise of
/// image `i` and decoder `k` comes from a seed fixed by (`noise_seed`, i, k), so two models
/// evaluated with the same seed see the same noise. Returns `[decoder][image]` images.
pub fn reconstruct(
    codec: &Codec,
    bits: u8,
    images: &Tensor,
    kind: ChannelKind,
    snr_db: f64,
    noise_seed: u64,
) -> Result<Vec<Tensor>> {
    let b = images.dim(0)?;
    let l = codec.encoder.symbols();
    let mean = codec
        .encoder
        .mean(&codec.encoder.features(images, false)?)?;
    let sent = transmit(&mean, bits)?;
    let mut out = Vec::new();
    for (k, dec) in codec.decoders.iter().enumerate() {
        let mut v = Vec::with_capacity(b * l);
        for i in 0..b {
            let seed = noise_seed ^ ((i as u64) << 20) ^ ((k as u64) << 48);
            v.extend(Channel::new(kind, snr_db, seed).equalised_noise_real(l));
        }
        let noise = Tensor::from_vec(v, (b, l), &Device::Cpu)?;
        let logits = dec.forward(&(&sent + noise)?, false)?;
        out.push(candle_nn::ops::sigmoid(&logits)?);
    }
    Ok(out)
}

/// Mean validation SSIM over the decoders at each SNR (AWGN) on the first `eval_images`
/// validation images.
fn val_ssim(codec: &Codec, tc: &CodecTrainConfig, val: &ImageSet) -> Result<Vec<f64>> {
    let idx: Vec<usize> = (0..tc.eval_images.min(val.len())).collect();
    let mut out = Vec::new();
    for &snr in &tc.eval_snrs_db {
        let mut sum = 0.0;
        let mut count = 0usize;
        for chunk in idx.chunks(100) {
            let x = val.batch(chunk)?;
            for rec in reconstruct(codec, tc.bits, &x, ChannelKind::Awgn, snr, 77)? {
                let s = batch_ssim(&rec, &x)?;
                sum += s.iter().sum::<f64>();
                count += s.len();
            }
        }
        out.push(sum / count.max(1) as f64);
    }
    Ok(out)
}

/// Per-batch statistics.
#[derive(Debug, Default, Clone, Copy)]
struct BatchStats {
    reward_sum: [f64; 2],
    reward_n: [usize; 2],
    decoder_loss: f64,
    policy_loss: f64,
    value_loss: f64,
}

/// The trainer: codec, optimisers, data.
pub struct Trainer {
    /// Configuration.
    pub tc: CodecTrainConfig,
    /// The codec.
    pub codec: Codec,
    enc_opt: AdamW,
    dec_opts: Vec<AdamW>,
    enc_vars: Vec<Var>,
    dec_vars: Vec<Vec<Var>>,
}

impl Trainer {
    /// A trainer around `codec`.
    pub fn new(tc: CodecTrainConfig, codec: Codec) -> Result<Self> {
        let enc_vars = codec.enc_vm.all_vars();
        let dec_vars: Vec<Vec<Var>> = codec.dec_vms.iter().map(|v| v.all_vars()).collect();
        let (enc_opt, dec_opts) = match tc.method {
            Method::Ppo => (
                adamw(enc_vars.clone(), tc.lr_encoder)?,
                dec_vars
                    .iter()
                    .map(|v| adamw(v.clone(), tc.lr_decoder))
                    .collect::<candle_core::Result<Vec<_>>>()?,
            ),
            // End to end: one optimiser over everything (the decoders' own are unused).
            Method::Mse => {
                let all: Vec<Var> = enc_vars
                    .iter()
                    .chain(dec_vars.iter().flatten())
                    .cloned()
                    .collect();
                (adamw(all, tc.lr_encoder)?, Vec::new())
            }
        };
        Ok(Self {
            tc,
            codec,
            enc_opt,
            dec_opts,
            enc_vars,
            dec_vars,
        })
    }

    fn conditions(&self, b: usize, rng: &mut ChaCha8Rng) -> (Vec<ChannelKind>, Vec<Vec<f64>>) {
        let kinds: Vec<ChannelKind> = (0..b)
            .map(|_| {
                if rng.random::<f64>() < self.tc.rayleigh_fraction {
                    ChannelKind::Rayleigh
                } else {
                    ChannelKind::Awgn
                }
            })
            .collect();
        let [lo, hi] = self.tc.snr_range_db;
        let snrs = (0..self.codec.decoders.len())
            .map(|_| (0..b).map(|_| rng.random_range(lo..=hi)).collect())
            .collect();
        (kinds, snrs)
    }

    fn record_rewards(stats: &mut BatchStats, kinds: &[ChannelKind], reward: &[f64]) {
        for (k, r) in kinds.iter().zip(reward) {
            let c = (*k == ChannelKind::Rayleigh) as usize;
            stats.reward_sum[c] += r;
            stats.reward_n[c] += 1;
        }
    }

    /// One PPO batch: decoders' local steps, then the encoder's step.
    fn ppo_batch(&mut self, x: &Tensor, rng: &mut ChaCha8Rng) -> Result<BatchStats> {
        let tc = self.tc.clone();
        let b = x.dim(0)?;
        let l = tc.symbols;
        let enc = &self.codec.encoder;
        let (kinds, snrs) = self.conditions(b, rng);
        let feats = enc.features(x, true)?;
        let mean = enc.mean(&feats)?;
        let log_std = enc
            .log_std
            .clamp(tc.log_std_range[0], tc.log_std_range[1])?;
        let eps: Vec<f32> = (0..b * l)
            .map(|_| StandardNormal.sample(rng))
            .collect::<Vec<f64>>()
            .iter()
            .map(|v| *v as f32)
            .collect();
        let eps = Tensor::from_vec(eps, (b, l), &Device::Cpu)?;
        // The exploration sample: a fixed action for the PPO term.
        let step = eps.broadcast_mul(&log_std.exp()?.unsqueeze(0)?)?;
        // Rows of the PPO term: B samples, or B antithetic pairs (2B rows, + then -).
        let pairs = if tc.antithetic { 2 } else { 1 };
        // A per-image tensor repeated for every sample row.
        let rows = |t: &Tensor| Tensor::cat(&vec![t; pairs], 0);
        let mean_rows = rows(&mean)?;
        let action = if tc.antithetic {
            Tensor::cat(&[(&mean + &step)?, (&mean - &step)?], 0)?.detach()
        } else {
            (&mean + &step)?.detach()
        };
        let x_rows = rows(x)?;
        let old_logp = gaussian_log_prob(&action, &mean_rows.detach(), &log_std.detach())?;
        let explored = transmit(&action, tc.bits)?;
        // What is deployed: the mean, through the straight-through quantiser.
        let sent = transmit(&mean, tc.bits)?;
        let sent_fixed = sent.detach();
        let noises: Vec<Tensor> = snrs
            .iter()
            .map(|s| draw_noise(&kinds, s, l, rng))
            .collect::<candle_core::Result<_>>()?;

        // Reward of the sampled action, then the decoders' local steps on the mean with the
        // encoder fixed.
        let mut stats = BatchStats::default();
        let mut reward = vec![0f64; b * pairs];
        for (k, dec) in self.codec.decoders.iter().enumerate() {
            let noise = rows(&noises[k])?;
            // Inference mode: the reward is what the deployed receiver would make of the
            // sample, and the exploration code does not leak into the batch-norm statistics
            // the receivers deploy with.
            let logits = dec.forward(&(&explored + noise)?, false)?;
            let s = batch_ssim(&candle_nn::ops::sigmoid(&logits)?, &x_rows)?;
            for (r, v) in reward.iter_mut().zip(&s) {
                *r += v / self.codec.decoders.len() as f64;
            }
            let y = (&sent_fixed + &noises[k])?;
            for _ in 0..tc.decoder_steps {
                let logits = dec.forward(&y, true)?;
                let loss = tc.loss.loss(&logits, x)?;
                let mut g = loss.backward()?;
                crate::ppo::clip_grads(&mut g, &self.dec_vars[k], tc.max_grad_norm)?;
                self.dec_opts[k].step(&g)?;
                stats.decoder_loss += loss.to_scalar::<f32>()? as f64
                    / (tc.decoder_steps * self.codec.decoders.len()) as f64;
            }
        }
        // Per image: the mean reward of its sample(s).
        let per_image: Vec<f64> = (0..b)
            .map(|i| (0..pairs).map(|p| reward[p * b + i]).sum::<f64>() / pairs as f64)
            .collect();
        Self::record_rewards(&mut stats, &kinds, &per_image);

        // Encoder: one PPO step with the value and the auxiliary term.
        let value = enc.value(&feats.detach())?;
        let value_rows = rows(&value)?;
        let n_rows = b * pairs;
        let r_t = Tensor::from_vec(
            reward.iter().map(|r| *r as f32).collect::<Vec<_>>(),
            n_rows,
            &Device::Cpu,
        )?;
        let adv: Vec<f32> = (&r_t - value_rows.detach())?.to_vec1()?;
        let mean_snr: Vec<f64> = (0..b)
            .map(|i| snrs.iter().map(|s| s[i]).sum::<f64>() / snrs.len() as f64)
            .collect();
        let adv_t = Tensor::from_vec(
            normalise_advantages(&adv, &mean_snr, pairs, tc.advantage_groups),
            n_rows,
            &Device::Cpu,
        )?;
        let logp = gaussian_log_prob(&action, &mean_rows, &log_std)?;
        let ratio = (logp - old_logp)?.exp()?;
        let policy_loss = crate::ppo::clipped_surrogate_loss(&ratio, &adv_t, tc.clip)?;
        let value_loss = (&value_rows - &r_t)?.sqr()?.mean_all()?;
        // The decoder-side term: the mean of every decoder's local loss on what it received,
        // differentiated through the channel into the encoder (the decoders are not stepped).
        let mut aux: Option<Tensor> = None;
        for (dec, noise) in self.codec.decoders.iter().zip(&noises) {
            let l = tc.loss.loss(&dec.forward(&(&sent + noise)?, true)?, x)?;
            aux = Some(match aux {
                None => l,
                Some(a) => (a + l)?,
            });
        }
        let aux = (aux.expect("at least one decoder") / self.codec.decoders.len() as f64)?;
        let total = ((&policy_loss + (&value_loss * tc.value_weight)?)? + (&aux * tc.aux_weight)?)?;
        let mut g = total.backward()?;
        crate::ppo::clip_grads(&mut g, &self.enc_vars, tc.max_grad_norm)?;
        self.enc_opt.step(&g)?;
        stats.policy_loss = policy_loss.to_scalar::<f32>()? as f64;
        stats.value_loss = value_loss.to_scalar::<f32>()? as f64;
        Ok(stats)
    }

    /// One end-to-end MSE batch.
    fn mse_batch(&mut self, x: &Tensor, rng: &mut ChaCha8Rng) -> Result<BatchStats> {
        let tc = self.tc.clone();
        let b = x.dim(0)?;
        let (kinds, snrs) = self.conditions(b, rng);
        let enc = &self.codec.encoder;
        let sent = transmit(&enc.mean(&enc.features(x, true)?)?, tc.bits)?;
        let mut stats = BatchStats::default();
        let mut reward = vec![0f64; b];
        let mut total: Option<Tensor> = None;
        let k_n = self.codec.decoders.len() as f64;
        for (k, dec) in self.codec.decoders.iter().enumerate() {
            let noise = draw_noise(&kinds, &snrs[k], tc.symbols, rng)?;
            let pred = candle_nn::ops::sigmoid(&dec.forward(&(&sent + noise)?, true)?)?;
            let s = batch_ssim(&pred.detach(), x)?;
            for (r, v) in reward.iter_mut().zip(&s) {
                *r += v / k_n;
            }
            let mse = (&pred - x)?.sqr()?.mean_all()?;
            stats.decoder_loss += mse.to_scalar::<f32>()? as f64 / k_n;
            total = Some(match total {
                None => mse,
                Some(t) => (t + mse)?,
            });
        }
        let total = (total.expect("at least one decoder") / k_n)?;
        let mut g = total.backward()?;
        let all: Vec<Var> = self
            .enc_vars
            .iter()
            .chain(self.dec_vars.iter().flatten())
            .cloned()
            .collect();
        crate::ppo::clip_grads(&mut g, &all, tc.max_grad_norm)?;
        self.enc_opt.step(&g)?;
        Self::record_rewards(&mut stats, &kinds, &reward);
        Ok(stats)
    }

    /// Trains one epoch over random batches of `train`; `rng` is the epoch's generator.
    fn epoch(
        &mut self,
        train: &ImageSet,
        rng: &mut ChaCha8Rng,
        progress: &Progress,
        epoch: usize,
    ) -> Result<EpochRow> {
        let t0 = Instant::now();
        let mut acc = BatchStats::default();
        let n = self.tc.batches_per_epoch;
        for i in 0..n {
            let idx: Vec<usize> = (0..self.tc.batch)
                .map(|_| rng.random_range(0..train.len()))
                .collect();
            let x = train.batch(&idx)?;
            let s = match self.tc.method {
                Method::Ppo => self.ppo_batch(&x, rng)?,
                Method::Mse => self.mse_batch(&x, rng)?,
            };
            for c in 0..2 {
                acc.reward_sum[c] += s.reward_sum[c];
                acc.reward_n[c] += s.reward_n[c];
            }
            acc.decoder_loss += s.decoder_loss / n as f64;
            acc.policy_loss += s.policy_loss / n as f64;
            acc.value_loss += s.value_loss / n as f64;
            if !(s.decoder_loss.is_finite() && s.policy_loss.is_finite()) {
                bail!("codec training diverged at epoch {epoch}, batch {i}: non-finite loss");
            }
            if (i + 1) % 50 == 0 {
                progress.println(&format!(
                    "epoch {epoch} batch {}/{n}: decoder loss {:.4}, reward {:.4}",
                    i + 1,
                    s.decoder_loss,
                    (s.reward_sum[0] + s.reward_sum[1])
                        / (s.reward_n[0] + s.reward_n[1]).max(1) as f64
                ));
            }
        }
        let mean = |c: usize| acc.reward_sum[c] / acc.reward_n[c].max(1) as f64;
        let std: Vec<f32> = self
            .codec
            .encoder
            .log_std
            .clamp(self.tc.log_std_range[0], self.tc.log_std_range[1])?
            .exp()?
            .to_vec1()?;
        Ok(EpochRow {
            epoch,
            batches: epoch * n,
            reward: (acc.reward_sum[0] + acc.reward_sum[1])
                / (acc.reward_n[0] + acc.reward_n[1]).max(1) as f64,
            reward_awgn: mean(0),
            reward_rayleigh: mean(1),
            decoder_loss: acc.decoder_loss,
            policy_loss: acc.policy_loss,
            value_loss: acc.value_loss,
            policy_std: std.iter().map(|v| *v as f64).sum::<f64>() / std.len() as f64,
            seconds: t0.elapsed().as_secs_f64(),
            val_ssim: String::new(),
        })
    }
}

/// An [`EpochRow`] as the per-epoch CSV writes it (losses and rewards to 6 decimals, the
/// wall time to 2).
#[derive(Debug, Default, Serialize)]
struct EpochCsvRow<'a> {
    epoch: usize,
    batches: usize,
    #[serde(serialize_with = "Fixed::<6>::serialize")]
    reward: f64,
    #[serde(serialize_with = "Fixed::<6>::serialize")]
    reward_awgn: f64,
    #[serde(serialize_with = "Fixed::<6>::serialize")]
    reward_rayleigh: f64,
    #[serde(serialize_with = "Fixed::<6>::serialize")]
    decoder_loss: f64,
    #[serde(serialize_with = "Fixed::<6>::serialize")]
    policy_loss: f64,
    #[serde(serialize_with = "Fixed::<6>::serialize")]
    value_loss: f64,
    #[serde(serialize_with = "Fixed::<6>::serialize")]
    policy_std: f64,
    #[serde(serialize_with = "Fixed::<2>::serialize")]
    seconds: f64,
    val_ssim: &'a str,
}

impl<'a> From<&'a EpochRow> for EpochCsvRow<'a> {
    fn from(r: &'a EpochRow) -> Self {
        Self {
            epoch: r.epoch,
            batches: r.batches,
            reward: r.reward,
            reward_awgn: r.reward_awgn,
            reward_rayleigh: r.reward_rayleigh,
            decoder_loss: r.decoder_loss,
            policy_loss: r.policy_loss,
            value_loss: r.value_loss,
            policy_std: r.policy_std,
            seconds: r.seconds,
            val_ssim: &r.val_ssim,
        }
    }
}

/// Trains a codec: resumes from the work directory's checkpoint when its configuration
/// matches, writes a checkpoint and a CSV row per epoch, and the model to `paths.out`.
/// Returns the final per-epoch rows of this call.
pub fn train(cfg: &SwarmConfig, tc: &CodecTrainConfig, paths: &RunPaths) -> Result<Vec<EpochRow>> {
    tc.validate()?;
    std::fs::create_dir_all(&paths.work)
        .with_context(|| format!("creating {}", paths.work.display()))?;
    let t_data = Instant::now();
    let train_set = ImageSet::render(cfg, tc.data_seed, tc.train_images, tc.wall_fraction)?;
    // The validation block only: the test block after it is `swarm eval codec`'s.
    let val_set = ImageSet::render(
        cfg,
        tc.data_seed + tc.train_images as u64,
        tc.test_images,
        tc.wall_fraction,
    )?;
    tracing::info!(
        train = train_set.len(),
        validation = val_set.len(),
        secs = t_data.elapsed().as_secs_f64(),
        "dataset rendered"
    );

    let state_path = paths.work.join("state.json");
    let mut start_epoch = 0;
    let codec = match std::fs::read_to_string(&state_path) {
        Ok(text) => {
            let st: CheckpointState = serde_json::from_str(&text)
                .with_context(|| format!("reading {}", state_path.display()))?;
            // More epochs may be asked of a finished run; anything else is another run.
            let same = CodecTrainConfig {
                epochs: tc.epochs,
                ..st.config.clone()
            } == *tc;
            if !same {
                bail!(
                    "{} holds a run with another configuration; use another --work directory or delete it",
                    paths.work.display()
                );
            }
            start_epoch = st.epochs_done;
            tracing::info!(epochs_done = start_epoch, "resuming from checkpoint");
            Codec::load(&paths.checkpoint())?.0
        }
        Err(_) => {
            if paths.csv().exists() {
                std::fs::remove_file(paths.csv())?;
            }
            Codec::new(tc, tc.seed)?
        }
    };
    let mut trainer = Trainer::new(tc.clone(), codec)?;
    let progress = Progress::new((tc.epochs - start_epoch.min(tc.epochs)) as u64);
    let mut rows = Vec::new();
    for epoch in start_epoch + 1..=tc.epochs {
        // One generator per epoch: a resumed run draws what an uninterrupted one would.
        let mut rng = ChaCha8Rng::seed_from_u64(tc.seed.wrapping_mul(1_000_003) ^ epoch as u64);
        let mut row = trainer.epoch(&train_set, &mut rng, &progress, epoch)?;
        let ssim = val_ssim(&trainer.codec, tc, &val_set)?;
        row.val_ssim = ssim
            .iter()
            .map(|s| format!("{s:.4}"))
            .collect::<Vec<_>>()
            .join(";");
        append_row(&paths.csv(), &EpochCsvRow::from(&row))?;
        save(
            &trainer.codec,
            tc,
            &paths.checkpoint(),
            &serde_json::Value::Null,
        )?;
        std::fs::write(
            &state_path,
            serde_json::to_string_pretty(&CheckpointState {
                config: tc.clone(),
                epochs_done: epoch,
            })?,
        )?;
        progress.tick(&format!(
            "{} epoch {epoch}/{}: reward {:.4} (awgn {:.4}, rayleigh {:.4}), decoder loss {:.4}, std {:.3}, test ssim at {:?} dB: {} ({:.0} s)",
            tc.method.name(),
            tc.epochs,
            row.reward,
            row.reward_awgn,
            row.reward_rayleigh,
            row.decoder_loss,
            row.policy_std,
            tc.eval_snrs_db,
            row.val_ssim,
            row.seconds
        ));
        rows.push(row);
    }
    progress.finish();
    let ssim = val_ssim(&trainer.codec, tc, &val_set)?;
    let metrics = serde_json::json!({
        "val_ssim_awgn": tc.eval_snrs_db.iter().zip(&ssim)
            .map(|(s, v)| serde_json::json!({"snr_db": s, "ssim": v})).collect::<Vec<_>>(),
        "epochs": tc.epochs,
    });
    save(&trainer.codec, tc, &paths.out, &metrics)?;
    tracing::info!(out = %paths.out.display(), "codec saved");
    Ok(rows)
}

/// The command line of `swarm train codec`.
#[derive(Debug, Clone, clap::Args)]
pub struct CodecTrainArgs {
    /// Methods to train: ppo (SemanticBC, shipped as `<out>/semantic`) and/or mse (the
    /// w/t MSE baseline, `<out>/mse`).
    #[arg(long, value_delimiter = ',', default_value = "ppo,mse")]
    pub methods: Vec<Method>,
    /// Receivers (decoders) K.
    #[arg(long)]
    pub receivers: Option<usize>,
    /// Epochs.
    #[arg(long)]
    pub epochs: Option<usize>,
    /// Batches per epoch.
    #[arg(long)]
    pub batches_per_epoch: Option<usize>,
    /// Training images.
    #[arg(long)]
    pub train_images: Option<usize>,
    /// Real channel values per frame (L).
    #[arg(long)]
    pub symbols: Option<usize>,
    /// Bits per quantised value.
    #[arg(long)]
    pub bits: Option<u8>,
    /// Training SNR range low,high (dB).
    #[arg(long, value_delimiter = ',')]
    pub snr_range_db: Option<Vec<f64>>,
    /// Learning rate of encoder and decoders.
    #[arg(long)]
    pub lr: Option<f64>,
    /// Weight of the decoder-side term in the encoder's loss.
    #[arg(long)]
    pub aux_weight: Option<f64>,
    /// Weighted-MSE weight of obstacle pixels in the decoders' loss.
    #[arg(long)]
    pub w_obstacle: Option<f64>,
    /// Weight of the mask BCE in the decoders' loss.
    #[arg(long)]
    pub bce_weight: Option<f64>,
    /// Weight of obstacle pixels inside the mask BCE (background 1).
    #[arg(long)]
    pub bce_w_obstacle: Option<f64>,
    /// One independent sample per image for the PPO term instead of antithetic pairs (see
    /// `CodecTrainConfig::antithetic`).
    #[arg(long)]
    pub no_antithetic: bool,
    /// SNR groups the advantages are normalised in (see `CodecTrainConfig::advantage_groups`).
    #[arg(long)]
    pub advantage_groups: Option<usize>,
    /// Share of dataset images laid out as a wall (default 0.25).
    #[arg(long)]
    pub wall_fraction: Option<f64>,
    /// Seed of initialisation, batches, channels and sampling.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Also train PPO codecs with these receiver counts for `--study-epochs` epochs (the
    /// decoder-loss curves of Figure 9b; no model is shipped).
    #[arg(long, value_delimiter = ',')]
    pub study_receivers: Vec<usize>,
    /// Epochs of each receiver-study run.
    #[arg(long, default_value_t = 5)]
    pub study_epochs: usize,
    /// Only the receiver-study runs (the methods' models are left as they are).
    #[arg(long)]
    pub study_only: bool,
    /// Where the shipped models go.
    #[arg(long, default_value = "models/codec")]
    pub out: PathBuf,
    /// Checkpoints (run the same command again to resume).
    #[arg(long, default_value = "runs/train-codec")]
    pub work: PathBuf,
    /// Per-epoch CSVs.
    #[arg(long, default_value = "results/codec/training")]
    pub results: PathBuf,
}

impl CodecTrainArgs {
    /// The configuration of `method` with the overrides applied.
    pub fn config(&self, method: Method) -> CodecTrainConfig {
        let d = CodecTrainConfig::default();
        CodecTrainConfig {
            method,
            receivers: self.receivers.unwrap_or(d.receivers),
            epochs: self.epochs.unwrap_or(d.epochs),
            batches_per_epoch: self.batches_per_epoch.unwrap_or(d.batches_per_epoch),
            train_images: self.train_images.unwrap_or(d.train_images),
            symbols: self.symbols.unwrap_or(d.symbols),
            bits: self.bits.unwrap_or(d.bits),
            seed: self.seed,
            snr_range_db: match self.snr_range_db.as_deref() {
                Some([lo, hi]) => [*lo, *hi],
                _ => d.snr_range_db,
            },
            lr_encoder: self.lr.unwrap_or(d.lr_encoder),
            lr_decoder: self.lr.unwrap_or(d.lr_decoder),
            aux_weight: self.aux_weight.unwrap_or(d.aux_weight),
            antithetic: !self.no_antithetic,
            advantage_groups: self.advantage_groups.unwrap_or(d.advantage_groups),
            wall_fraction: self.wall_fraction.unwrap_or(d.wall_fraction),
            loss: DecoderLoss {
                w_obstacle: self.w_obstacle.unwrap_or(d.loss.w_obstacle),
                bce_weight: self.bce_weight.unwrap_or(d.loss.bce_weight),
                bce_w_obstacle: self.bce_w_obstacle.unwrap_or(d.loss.bce_w_obstacle),
                ..d.loss
            },
            ..d
        }
    }
}

/// Runs `swarm train codec`: each method, then the receiver study; copies every run's CSV
/// to `results`.
pub fn run(cfg: &SwarmConfig, args: &CodecTrainArgs) -> Result<()> {
    let methods: &[Method] = if args.study_only { &[] } else { &args.methods };
    let mut jobs: Vec<(String, CodecTrainConfig, Option<PathBuf>)> = methods
        .iter()
        .map(|m| {
            (
                m.name().to_string(),
                args.config(*m),
                Some(args.out.join(m.name())),
            )
        })
        .collect();
    for &k in &args.study_receivers {
        let mut tc = args.config(Method::Ppo);
        tc.receivers = k;
        tc.epochs = args.study_epochs;
        jobs.push((format!("receivers-{k}"), tc, None));
    }
    std::fs::create_dir_all(&args.results)
        .with_context(|| format!("creating {}", args.results.display()))?;
    for (name, tc, out) in jobs {
        let t0 = Instant::now();
        let work = args.work.join(&name);
        let paths = RunPaths {
            out: out.unwrap_or_else(|| work.join("model")),
            work,
        };
        tracing::info!(run = %name, config = ?tc, "codec training starts");
        let rows = train(cfg, &tc, &paths)?;
        std::fs::copy(paths.csv(), args.results.join(format!("{name}.csv")))
            .with_context(|| format!("copying {}", paths.csv().display()))?;
        let last = rows.last().map(|r| r.val_ssim.clone()).unwrap_or_default();
        let msg = format!(
            "{name}: {} epochs in {:.0} s; validation SSIM (AWGN {:?} dB) {last}; model {}",
            rows.len(),
            t0.elapsed().as_secs_f64(),
            tc.eval_snrs_db,
            paths.out.display()
        );
        tracing::info!("{msg}");
        println!("{msg}");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn invalid_settings_are_named() {
        assert!(CodecTrainConfig::default().validate().is_ok());
        for bad in [-0.5, f64::NAN] {
            let mut tc = CodecTrainConfig::default();
            tc.loss.bce_w_obstacle = bad;
            let err = tc.validate().unwrap_err().to_string();
            assert!(err.contains("loss weights"), "{err}");
        }
        let tc = CodecTrainConfig {
            snr_range_db: [4.0, -4.0],
            ..Default::default()
        };
        let err = tc.validate().unwrap_err().to_string();
        assert!(err.contains("snr_range_db"), "{err}");
    }

    #[test]
    fn advantages_are_normalised_per_snr_group_by_the_pair_differences() {
        // Two images, antithetic pairs: rows [img0+, img1+, img0-, img1-].
        let adv = [0.10f32, 0.50, 0.08, 0.30];
        let snr = [-8.0, 16.0];
        // One group: plain batch normalisation.
        let m = 0.245f32;
        let sd = (adv.iter().map(|a| (a - m).powi(2)).sum::<f32>() / 4.0).sqrt();
        for groups in [0, 1] {
            let whole = normalise_advantages(&adv, &snr, 2, groups);
            for (w, a) in whole.iter().zip(&adv) {
                assert!((w - (a - m) / sd).abs() < 1e-4, "{w} vs {}", (a - m) / sd);
            }
        }
        // One group per image: every pair gets the same +-D/R, D the batch's rms half
        // difference, however small its own difference (0.01 vs 0.10).
        let d = ((0.01f32.powi(2) + 0.10f32.powi(2)) / 2.0).sqrt();
        let grouped = normalise_advantages(&adv, &snr, 2, 2);
        for (g, sign) in grouped.iter().zip([1.0f32, 1.0, -1.0, -1.0]) {
            assert!((g - sign * d / sd).abs() < 1e-3, "{grouped:?}");
        }
        // The groups follow the SNR ranking, not the row order.
        let swapped = normalise_advantages(&[0.50, 0.10, 0.30, 0.08], &[16.0, -8.0], 2, 2);
        assert!((swapped[1] - d / sd).abs() < 1e-3 && (swapped[3] + d / sd).abs() < 1e-3);
    }

    #[test]
    fn ppo_surrogate_sign_and_clipping_on_a_toy_case() {
        use crate::ppo::clipped_surrogate_loss;
        // Positive advantage: raising the ratio lowers the loss until 1 + clip, then flat.
        let adv = Tensor::new(&[1f32], &Device::Cpu).unwrap();
        let at = |r: f32| {
            let ratio = Var::new(&[r], &Device::Cpu).unwrap();
            let l = clipped_surrogate_loss(ratio.as_tensor(), &adv, 0.2).unwrap();
            let g = l.backward().unwrap();
            let grad: Vec<f32> = g.get(ratio.as_tensor()).unwrap().to_vec1().unwrap();
            (l.to_scalar::<f32>().unwrap(), grad[0])
        };
        assert_eq!(at(1.0), (-1.0, -1.0));
        let (l, g) = at(1.5);
        assert!((l + 1.2).abs() < 1e-6 && g == 0.0, "{l} {g}");
        // Negative advantage: clipped below at 1 - clip.
        let adv = Tensor::new(&[-2f32], &Device::Cpu).unwrap();
        let ratio = Var::new(&[0.5f32], &Device::Cpu).unwrap();
        let l = clipped_surrogate_loss(ratio.as_tensor(), &adv, 0.2).unwrap();
        assert!((l.to_scalar::<f32>().unwrap() - 1.6).abs() < 1e-6);
    }

    #[test]
    fn gaussian_log_prob_matches_the_closed_form() {
        let a = Tensor::new(&[[0.5f32, -1.0]], &Device::Cpu).unwrap();
        let m = Tensor::new(&[[0f32, 0.0]], &Device::Cpu).unwrap();
        let ls = Tensor::new(&[0f32, 2f32.ln()], &Device::Cpu).unwrap();
        let got: Vec<f32> = gaussian_log_prob(&a, &m, &ls).unwrap().to_vec1().unwrap();
        let want = -0.5 * (0.25 + 0.25) - 2f64.ln() - LN_2PI;
        assert!((got[0] as f64 - want).abs() < 1e-5, "{got:?} {want}");
    }

    fn tiny(method: Method) -> CodecTrainConfig {
        CodecTrainConfig {
            method,
            symbols: 32,
            bits: 6,
            receivers: 2,
            batch: 8,
            epochs: 1,
            batches_per_epoch: 1,
            train_images: 16,
            test_images: 8,
            eval_images: 8,
            eval_snrs_db: vec![10.0],
            ..Default::default()
        }
    }

    #[test]
    fn the_wall_fraction_draws_that_share_of_walls_and_zero_keeps_the_old_images() {
        let cfg = SwarmConfig::default_config();
        let walls = |f: f64| {
            (0..4000)
                .filter(|s| dataset_layout(*s, f).is_some())
                .count()
        };
        assert_eq!(walls(0.0), 0);
        assert_eq!(walls(1.0), 4000);
        let quarter = walls(0.25);
        assert!((900..1100).contains(&quarter), "{quarter} walls in 4000");
        // A fraction of 0 renders what the codecs shipped before the option saw.
        let sc = Scenario::generate(&cfg, 7, 3 + 7 % 6).unwrap();
        let cam = leader::broadcaster::camera(&cfg);
        let (obstacles, followers) = crate::render::scenario_discs(&cfg, &sc);
        let old = semantic_image(&cam.render(&obstacles, &followers));
        assert_eq!(dataset_image(&cfg, 7, 0.0).unwrap(), old);
        // A wall seed renders its wall: another image than the scattered one.
        let seed = (0..100)
            .find(|s| dataset_layout(*s, 0.25).is_some())
            .unwrap();
        assert_ne!(
            dataset_image(&cfg, seed, 0.25).unwrap(),
            dataset_image(&cfg, seed, 0.0).unwrap()
        );
        let tc = CodecTrainConfig {
            wall_fraction: 1.5,
            ..Default::default()
        };
        let err = tc.validate().unwrap_err().to_string();
        assert!(err.contains("wall_fraction"), "{err}");
    }

    #[test]
    fn a_tiny_training_lowers_the_loss() {
        let cfg = SwarmConfig::default_config();
        let train = ImageSet::render(&cfg, 3, 8, 0.25).unwrap();
        for (method, antithetic) in [
            (Method::Ppo, false),
            (Method::Ppo, true),
            (Method::Mse, false),
        ] {
            let tc = CodecTrainConfig {
                antithetic,
                ..tiny(method)
            };
            let mut t = Trainer::new(tc.clone(), Codec::new(&tc, 3).unwrap()).unwrap();
            let mut rng = ChaCha8Rng::seed_from_u64(9);
            let x = train.batch(&(0..8).collect::<Vec<_>>()).unwrap();
            let mut first = None;
            let mut last = 0.0;
            for _ in 0..25 {
                let s = match method {
                    Method::Ppo => t.ppo_batch(&x, &mut rng).unwrap(),
                    Method::Mse => t.mse_batch(&x, &mut rng).unwrap(),
                };
                // One reward per image, whatever the number of samples per image.
                assert_eq!(s.reward_n[0] + s.reward_n[1], 8);
                assert!(s.policy_loss.is_finite() && s.value_loss.is_finite());
                first.get_or_insert(s.decoder_loss);
                last = s.decoder_loss;
            }
            let first = first.unwrap();
            assert!(
                last < 0.7 * first,
                "{method:?} (antithetic {antithetic}): {first} -> {last}"
            );
        }
    }

    /// The per-epoch CSV through `append_row` reads as the hand-made header and lines did.
    #[test]
    fn epoch_csv_is_byte_identical_to_the_hand_made_lines() {
        let path = std::env::temp_dir().join(format!("codec-epoch-{}.csv", std::process::id()));
        let _ = std::fs::remove_file(&path);
        let v = [
            -0.0,
            1.0 / 3.0,
            -2.0 / 3.0,
            1e-7,
            0.0049999,
            12345.678915,
            f64::NAN,
            2.0,
        ];
        let mut expected = String::from("epoch,batches,reward,reward_awgn,reward_rayleigh,decoder_loss,policy_loss,value_loss,policy_std,seconds,val_ssim\n");
        for i in 0..v.len() {
            let at = |j: usize| v[(i + j) % v.len()];
            let r = EpochRow {
                epoch: i + 1,
                batches: 100 * i,
                reward: at(0),
                reward_awgn: at(1),
                reward_rayleigh: at(2),
                decoder_loss: at(3),
                policy_loss: at(4),
                value_loss: at(5),
                policy_std: at(6),
                seconds: at(7),
                val_ssim: if i == 0 {
                    String::new()
                } else {
                    "0.5000;0.6123".into()
                },
            };
            append_row(&path, &EpochCsvRow::from(&r)).unwrap();
            // The old writer, verbatim.
            expected += &format!(
                "{},{},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.2},{}\n",
                r.epoch,
                r.batches,
                r.reward,
                r.reward_awgn,
                r.reward_rayleigh,
                r.decoder_loss,
                r.policy_loss,
                r.value_loss,
                r.policy_std,
                r.seconds,
                r.val_ssim
            );
        }
        let written = std::fs::read_to_string(&path).unwrap();
        std::fs::remove_file(&path).unwrap();
        assert_eq!(written, expected);
    }

    #[test]
    fn train_writes_a_loadable_codec_and_resumes() {
        let cfg = SwarmConfig::default_config();
        let dir = std::env::temp_dir().join(format!("codec-train-{}", std::process::id()));
        let mut tc = tiny(Method::Ppo);
        let paths = RunPaths {
            work: dir.join("work"),
            out: dir.join("out"),
        };
        let rows = train(&cfg, &tc, &paths).unwrap();
        assert_eq!(rows.len(), 1);
        // The second call with one more epoch trains only that epoch; another
        // configuration in the same work directory is refused.
        tc.epochs = 2;
        let rows = train(&cfg, &tc, &paths).unwrap();
        assert_eq!(rows.iter().map(|r| r.epoch).collect::<Vec<_>>(), vec![2]);
        let csv = std::fs::read_to_string(paths.csv()).unwrap();
        assert_eq!(csv.lines().count(), 3, "{csv}");
        tc.bits = 5;
        let err = train(&cfg, &tc, &paths).unwrap_err().to_string();
        assert!(err.contains("another configuration"), "{err}");
        tc.bits = 6;
        let (codec, manifest) = Codec::load(&paths.out).unwrap();
        assert_eq!(codec.decoders.len(), 2);
        assert_eq!(manifest.symbols, 32);
        // The shipped files drive the process-side scheme objects.
        let mut rx = follower::scheme::SemanticReceiver::load(&paths.out, 1).unwrap();
        let tx = leader::codec::SemanticScheme::load(&paths.out).unwrap();
        let img = dataset_image(&cfg, 3, 0.0).unwrap();
        let frame = tx.frame(&img).unwrap().to_bytes();
        let mut ch = Channel::new(ChannelKind::Awgn, 5.0, 1);
        use follower::scheme::ReceiveScheme;
        let out = rx.decode_image(&frame, &mut ch).unwrap();
        assert_eq!(out.pixels.len(), PIXELS);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// Every shipped codec manifest says which seeds trained, chose and scored, as `save`
    /// writes it for its configuration; the test block follows the validation block.
    #[test]
    fn shipped_manifests_say_which_seeds_chose_and_which_scored() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/codec");
        let mut seen = 0;
        for codec in ["semantic", "mse"] {
            for file in ["encoder", "decoder-0", "decoder-1", "decoder-2"] {
                let path = root.join(codec).join(format!("{file}.json"));
                let m: serde_json::Value =
                    serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
                let t = &m["training"];
                let c = &t["config"];
                let at = |k: &str| c[k].as_u64().unwrap();
                let val_first = at("data_seed") + at("train_images");
                let test_first = val_first + at("test_images");
                let seeds = |k: &str| serde_json::from_value::<[u64; 2]>(t[k].clone()).unwrap();
                assert_eq!(
                    seeds("train_seeds"),
                    [at("data_seed"), val_first],
                    "{path:?}"
                );
                assert_eq!(
                    seeds("validation_seeds"),
                    [val_first, test_first],
                    "{path:?}"
                );
                assert_eq!(
                    seeds("test_seeds"),
                    [test_first, test_first + at("test_images")],
                    "{path:?}"
                );
                assert_eq!(t["selection"], CODEC_SELECTION, "{path:?}");
                seen += 1;
            }
        }
        assert_eq!(seen, 8);
    }
}
