//! MASIA (Guan et al., NeurIPS 2022) ported to the project's MAPPO: followers that send each
//! other their inputs and aggregate them by self-supervised attention, the paper's Figure 14
//! rival. "MASIA (MAPPO port)" wherever it is named.
//!
//! What follows the official code (`chenf-ai/MASIA`: `ob_attn_ae.py`, `masia_agent.py`):
//! - the message of follower i is its own input x_i = [o_i, onehot(slot i)] (`MESSAGE_DIM`),
//!   no sender-side encoder, no last action;
//! - the aggregation encoder: q, k ([`ATTN_DIM`]) and v ([`ENC_HIDDEN`]) from every message,
//!   softmax(q k^T / sqrt(16)) over the senders, one GRU cell of [`ENC_HIDDEN`] shared by the
//!   slots but with a hidden state per slot, Linear to [`LATENT_PER_SLOT`]; the slots
//!   concatenated in id order into z ([`Z_DIM`] = 8 x [`MAX_SLOTS`]);
//! - the focusing gate w_i = sigmoid(Linear(x_i -> Z_DIM)); the actor input
//!   [Linear(o_i -> 32), w_i * z, onehot(i)] -> Linear 64, ReLU -> GRU cell 64 -> the head.
//!
//! What is adapted, and why:
//! - a Gaussian action head (mean Linear(64 -> 2), norm clipped to 1 as in
//!   [`crate::policy`], state-independent `log_std`) in place of Q-values: MAPPO's actor and
//!   the physics' continuous acceleration;
//! - removed or silent followers are *masked*: their keys get no attention weight, their z
//!   slot is zero and their encoder hidden state is reset, so a follower that comes back
//!   starts from a fresh state. Zeroing the message instead would still hand the softmax a
//!   key (its bias), i.e. a phantom sender. The official code always has all agents;
//! - the aggregator reads the messages of the previous tick (its own included), the actor
//!   its own observation of this tick: what a radio gives without a second round trip per
//!   tick; training uses the same delay ([`MessageTiming`]; the same-tick alternative, a
//!   two-phase tick, was trained and measured against it: ARCHITECTURE.md, "MASIA").
//!
//! o_i is the DecAF observation ([`crate::observation`], local sensing only): MASIA's
//! followers know what they sense and what the others tell them, not the leader's map.

use crate::observation::OBS_DIM;
use crate::policy::{clip_unit_norm, policy_paths, PolicyError, PolicyManifest};
use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::rnn::{GRUConfig, GRUState, GRU, RNN};
use candle_nn::{linear, Init, Linear, VarBuilder, VarMap};
use nalgebra::Vector2;
use std::path::Path;

/// Message slots (the official N): the largest swarm the policies are trained on.
pub const MAX_SLOTS: usize = 8;
/// A message: the sender's observation and the one-hot of its slot.
pub const MESSAGE_DIM: usize = OBS_DIM + MAX_SLOTS;
/// Query and key width.
pub const ATTN_DIM: usize = 16;
/// Value width and the encoder GRU's hidden width.
pub const ENC_HIDDEN: usize = 32;
/// Latent features per slot.
pub const LATENT_PER_SLOT: usize = 8;
/// Width of z.
pub const Z_DIM: usize = LATENT_PER_SLOT * MAX_SLOTS;
/// Width of the observation embedding.
pub const OB_EMBED: usize = 32;
/// The actor's hidden and GRU width.
pub const ACTOR_HIDDEN: usize = 64;
/// The forward pass this build computes with messages of the previous tick, recorded in its
/// manifests ([`MessageTiming::actor_version`]).
pub const MASIA_VERSION: &str = "masia-mappo-port-1: masked-attention, previous-tick-messages";
/// The same forward pass with messages of the same tick (a two-phase tick).
pub const MASIA_VERSION_SAME_TICK: &str =
    "masia-mappo-port-1: masked-attention, same-tick-messages";

/// Which tick's messages the aggregator of tick t reads. A policy is trained with one and
/// deployed with the same (its manifest's `actor` says which).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MessageTiming {
    /// Tick t - 1's (none at the first tick): every follower sends and acts in one pass,
    /// what a radio gives with no second round trip per tick.
    #[default]
    PreviousTick,
    /// Tick t's: every follower sends its message, waits for the others' of the same tick
    /// (a two-phase tick, one more round trip on the bus), then acts.
    SameTick,
}

impl MessageTiming {
    /// Both timings.
    pub const ALL: [Self; 2] = [Self::PreviousTick, Self::SameTick];

    /// Ticks between the messages the aggregator reads and the tick it decides on.
    pub fn lag(self) -> usize {
        match self {
            Self::PreviousTick => 1,
            Self::SameTick => 0,
        }
    }

    /// The manifest's `actor` for a policy trained with this timing.
    pub fn actor_version(self) -> &'static str {
        match self {
            Self::PreviousTick => MASIA_VERSION,
            Self::SameTick => MASIA_VERSION_SAME_TICK,
        }
    }

    /// The timing a manifest's `actor` names, if it names one this build computes.
    pub fn from_actor_version(actor: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|t| t.actor_version() == actor)
    }

    /// The name used on the command line and in tables.
    pub fn name(self) -> &'static str {
        match self {
            Self::PreviousTick => "previous-tick",
            Self::SameTick => "same-tick",
        }
    }
}

impl std::str::FromStr for MessageTiming {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|t| t.name() == s)
            .ok_or_else(|| format!("message timing {s:?}: \"previous-tick\" or \"same-tick\""))
    }
}
/// Bytes of one message on the wire's payload: the observation as f32 (the slot is the
/// sender's id, which the frame carries anyway).
pub const MESSAGE_BYTES: usize = OBS_DIM * 4;
/// `kind` of a MASIA manifest.
pub const MASIA_KIND: &str = "masia";

/// Follower `slot`'s message for its observation `obs`.
pub fn message(obs: &[f32; OBS_DIM], slot: usize) -> [f32; MESSAGE_DIM] {
    let mut m = [0f32; MESSAGE_DIM];
    m[..OBS_DIM].copy_from_slice(obs);
    if slot < MAX_SLOTS {
        m[OBS_DIM + slot] = 1.0;
    }
    m
}

fn gru(inputs: usize, hidden: usize, vb: VarBuilder) -> candle_core::Result<GRU> {
    candle_nn::rnn::gru(inputs, hidden, GRUConfig::default(), vb)
}

/// The aggregation encoder: every slot's message -> z.
pub struct Encoder {
    query: Linear,
    key: Linear,
    value: Linear,
    rnn: GRU,
    out: Linear,
}

impl Encoder {
    /// Parameters `query`, `key`, `value`, `rnn`, `out` under `vb`.
    pub fn new(vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            query: linear(MESSAGE_DIM, ATTN_DIM, vb.pp("query"))?,
            key: linear(MESSAGE_DIM, ATTN_DIM, vb.pp("key"))?,
            value: linear(MESSAGE_DIM, ENC_HIDDEN, vb.pp("value"))?,
            rnn: gru(ENC_HIDDEN, ENC_HIDDEN, vb.pp("rnn"))?,
            out: linear(ENC_HIDDEN, LATENT_PER_SLOT, vb.pp("out"))?,
        })
    }

    /// One tick for `e` receivers: messages `x` (e, MAX_SLOTS, MESSAGE_DIM), `mask` (e,
    /// MAX_SLOTS) 1 where a message arrived, hidden states `h` (e * MAX_SLOTS, ENC_HIDDEN).
    /// Returns z (e, Z_DIM) and the new hidden states (zero in masked slots).
    pub fn step(
        &self,
        x: &Tensor,
        mask: &Tensor,
        h: &Tensor,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        let e = x.dim(0)?;
        let rows = x.reshape((e * MAX_SLOTS, MESSAGE_DIM))?;
        let q = self
            .query
            .forward(&rows)?
            .reshape((e, MAX_SLOTS, ATTN_DIM))?;
        let k = self.key.forward(&rows)?.reshape((e, MAX_SLOTS, ATTN_DIM))?;
        let v = self
            .value
            .forward(&rows)?
            .reshape((e, MAX_SLOTS, ENC_HIDDEN))?;
        let energy = (q.matmul(&k.transpose(1, 2)?.contiguous()?)? / (ATTN_DIM as f64).sqrt())?;
        // A silent sender's key gets -1e9: no weight after the softmax. Every receiver has at
        // least its own message, so no row is all masked.
        let key_bias = ((mask - 1.0)? * 1e9)?.unsqueeze(1)?;
        // `softmax` (built of differentiable ops), not `softmax_last_dim`: that custom op has
        // no backward pass, so q and k would silently get no gradient (a lab test caught it).
        let score = candle_nn::ops::softmax(&energy.broadcast_add(&key_bias)?, D::Minus1)?;
        let attended = score.matmul(&v)?.reshape((e * MAX_SLOTS, ENC_HIDDEN))?;
        let slot_mask = mask.reshape((e * MAX_SLOTS, 1))?;
        let state = GRUState { h: h.clone() };
        let h_new = self
            .rnn
            .step(&attended, &state)?
            .h
            .broadcast_mul(&slot_mask)?;
        let z = self
            .out
            .forward(&h_new)?
            .broadcast_mul(&slot_mask)?
            .reshape((e, Z_DIM))?;
        Ok((z, h_new))
    }
}

/// The gated, recurrent actor.
pub struct Actor {
    gate: Linear,
    ob_fc: Linear,
    fc1: Linear,
    rnn: GRU,
    mean: Linear,
    /// Log standard deviation (2) of the Gaussian.
    pub log_std: candle_core::Tensor,
}

impl Actor {
    /// Parameters `gate`, `ob_fc`, `fc1`, `rnn`, `mean`, `log_std` under `vb`.
    pub fn new(vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            gate: linear(MESSAGE_DIM, Z_DIM, vb.pp("gate"))?,
            ob_fc: linear(OBS_DIM, OB_EMBED, vb.pp("ob_fc"))?,
            fc1: linear(OB_EMBED + Z_DIM + MAX_SLOTS, ACTOR_HIDDEN, vb.pp("fc1"))?,
            rnn: gru(ACTOR_HIDDEN, ACTOR_HIDDEN, vb.pp("rnn"))?,
            mean: linear(ACTOR_HIDDEN, 2, vb.pp("mean"))?,
            log_std: vb.get_with_hints(
                2,
                "log_std",
                Init::Const(crate::policy::INITIAL_LOG_STD),
            )?,
        })
    }

    /// One tick for `b` followers: own inputs `x` (b, MESSAGE_DIM) (this tick's), the z each
    /// aggregated (b, Z_DIM), hidden states `h` (b, ACTOR_HIDDEN). Returns the mean action
    /// (b, 2), norm at most 1, and the new hidden states.
    pub fn step(
        &self,
        x: &Tensor,
        z: &Tensor,
        h: &Tensor,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        let obs = x.narrow(1, 0, OBS_DIM)?;
        let slot = x.narrow(1, OBS_DIM, MAX_SLOTS)?;
        let w = candle_nn::ops::sigmoid(&self.gate.forward(x)?)?;
        let input = Tensor::cat(&[self.ob_fc.forward(&obs)?, (w * z)?, slot], D::Minus1)?;
        let hidden = nn::ops::relu(&self.fc1.forward(&input)?)?;
        let h_new = self.rnn.step(&hidden, &GRUState { h: h.clone() })?.h;
        let mean = clip_unit_norm(&self.mean.forward(&h_new)?)?;
        Ok((mean, h_new))
    }
}

/// Variable-name prefixes of the two networks, for training.
pub mod parts {
    /// The aggregation encoder.
    pub const ENCODER: &str = "encoder.";
    /// The actor (gate included).
    pub const ACTOR: &str = "actor.";
}

/// Encoder and actor with the action scale: what a MASIA follower runs.
pub struct MasiaPolicy {
    /// The aggregation encoder.
    pub encoder: Encoder,
    /// The actor.
    pub actor: Actor,
    /// Acceleration per unit of output, m/s^2.
    pub accel_scale: f64,
    /// Which tick's messages the aggregator reads.
    pub timing: MessageTiming,
}

impl MasiaPolicy {
    /// Builds both networks under `vb` (`encoder.*`, `actor.*`).
    pub fn new(
        vb: VarBuilder,
        accel_scale: f64,
        timing: MessageTiming,
    ) -> candle_core::Result<Self> {
        Ok(Self {
            encoder: Encoder::new(vb.pp("encoder"))?,
            actor: Actor::new(vb.pp("actor"))?,
            accel_scale,
            timing,
        })
    }
}

/// One follower's recurrent state: its encoder's per-slot hidden states and its actor's.
pub struct MasiaMemory {
    enc_h: Tensor,
    act_h: Tensor,
}

impl MasiaMemory {
    /// The state at take-off (zeros).
    pub fn new() -> candle_core::Result<Self> {
        Ok(Self {
            enc_h: Tensor::zeros((MAX_SLOTS, ENC_HIDDEN), DType::F32, &Device::Cpu)?,
            act_h: Tensor::zeros((1, ACTOR_HIDDEN), DType::F32, &Device::Cpu)?,
        })
    }
}

impl MasiaPolicy {
    /// The deployed action (the mean, m/s^2) of a follower with input `own` of this tick,
    /// given the messages that arrived of the tick [`Self::timing`] names (`inbox[s]` from
    /// slot `s`, the follower's own included). An empty inbox (the first tick under
    /// previous-tick timing) gives z = 0 and leaves the encoder's state as it is, as in
    /// training.
    pub fn act(
        &self,
        memory: &mut MasiaMemory,
        own: &[f32; MESSAGE_DIM],
        inbox: &[Option<[f32; MESSAGE_DIM]>; MAX_SLOTS],
    ) -> Result<Vector2<f64>, PolicyError> {
        let dev = Device::Cpu;
        let (z, enc_h) = if inbox.iter().all(Option::is_none) {
            (
                Tensor::zeros((1, Z_DIM), DType::F32, &dev)?,
                memory.enc_h.clone(),
            )
        } else {
            let mut x = vec![0f32; MAX_SLOTS * MESSAGE_DIM];
            let mut mask = [0f32; MAX_SLOTS];
            for (s, m) in inbox.iter().enumerate() {
                if let Some(m) = m {
                    x[s * MESSAGE_DIM..(s + 1) * MESSAGE_DIM].copy_from_slice(m);
                    mask[s] = 1.0;
                }
            }
            let xt = Tensor::from_vec(x, (1, MAX_SLOTS, MESSAGE_DIM), &dev)?;
            let mt = Tensor::from_slice(&mask, (1, MAX_SLOTS), &dev)?;
            self.encoder.step(&xt, &mt, &memory.enc_h)?
        };
        let own_t = Tensor::from_slice(own.as_slice(), (1, MESSAGE_DIM), &dev)?;
        let (mean, act_h) = self.actor.step(&own_t, &z, &memory.act_h)?;
        let m: Vec<f32> = mean.flatten_all()?.to_vec1()?;
        let a = Vector2::new(m[0] as f64, m[1] as f64) * self.accel_scale;
        if !a.iter().all(|v| v.is_finite()) {
            return Err(PolicyError::NonFinite);
        }
        memory.enc_h = enc_h;
        memory.act_h = act_h;
        Ok(a)
    }
}

/// Loads a MASIA policy saved with [`crate::policy::save`] (manifest kind [`MASIA_KIND`],
/// actor [`MASIA_VERSION`] or [`MASIA_VERSION_SAME_TICK`], which sets its timing).
pub fn load(stem: &Path) -> Result<(MasiaPolicy, PolicyManifest, VarMap), PolicyError> {
    let (w, m) = policy_paths(stem);
    let manifest = crate::policy::read_manifest(&m)?;
    let timing = MessageTiming::from_actor_version(&manifest.actor);
    let Some(timing) = timing.filter(|_| manifest.kind == MASIA_KIND) else {
        return Err(PolicyError::Incompatible {
            path: m.display().to_string(),
            what: format!("kind {:?}, actor {:?}", manifest.kind, manifest.actor),
            expected: format!(
                "kind {MASIA_KIND:?}, actor {MASIA_VERSION:?} or {MASIA_VERSION_SAME_TICK:?} \
                 (retrain with `swarm train policy --method masia`)"
            ),
        });
    };
    if manifest.obs_dim != OBS_DIM || manifest.hidden != ACTOR_HIDDEN {
        return Err(PolicyError::Incompatible {
            path: m.display().to_string(),
            what: format!("obs_dim {} hidden {}", manifest.obs_dim, manifest.hidden),
            expected: format!("obs_dim {OBS_DIM} hidden {ACTOR_HIDDEN}"),
        });
    }
    crate::policy::check_accel_scale(&manifest, &m)?;
    let mut varmap = VarMap::new();
    let policy = MasiaPolicy::new(
        VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu),
        manifest.accel_scale,
        timing,
    )?;
    varmap.load(&w).map_err(|e| PolicyError::Weights {
        path: w.display().to_string(),
        detail: e.to_string(),
    })?;
    Ok((policy, manifest, varmap))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn policy() -> (MasiaPolicy, VarMap) {
        let vm = VarMap::new();
        let p = MasiaPolicy::new(
            VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
            5.0,
            MessageTiming::PreviousTick,
        )
        .unwrap();
        (p, vm)
    }

    fn random_message(seed: u32, slot: usize) -> [f32; MESSAGE_DIM] {
        let mut obs = [0f32; OBS_DIM];
        for (k, o) in obs.iter_mut().enumerate() {
            *o = ((seed as f32 * 0.37 + k as f32 * 0.11).sin()) * 0.8;
        }
        message(&obs, slot)
    }

    #[test]
    fn a_silent_slot_is_no_sender_at_all() {
        let (p, _) = policy();
        let e = 2;
        let mut x = vec![0f32; e * MAX_SLOTS * MESSAGE_DIM];
        for s in 0..MAX_SLOTS {
            let m = random_message(s as u32, s);
            x[s * MESSAGE_DIM..(s + 1) * MESSAGE_DIM].copy_from_slice(&m);
            // Receiver 1: slot 5 sends garbage, but is masked.
            let at = (MAX_SLOTS + s) * MESSAGE_DIM;
            if s == 5 {
                x[at..at + MESSAGE_DIM].fill(7.0);
            } else {
                x[at..at + MESSAGE_DIM].copy_from_slice(&m);
            }
        }
        let mut mask = vec![1f32; e * MAX_SLOTS];
        mask[5] = 0.0;
        mask[MAX_SLOTS + 5] = 0.0;
        let xt = Tensor::from_vec(x, (e, MAX_SLOTS, MESSAGE_DIM), &Device::Cpu).unwrap();
        let mt = Tensor::from_vec(mask, (e, MAX_SLOTS), &Device::Cpu).unwrap();
        let h = Tensor::ones((e * MAX_SLOTS, ENC_HIDDEN), DType::F32, &Device::Cpu).unwrap();
        let (z, h2) = p.encoder.step(&xt, &mt, &h).unwrap();
        let z = z.to_vec2::<f32>().unwrap();
        // What a masked slot says changes nothing, and its slot of z is zero.
        for (a, b) in z[0].iter().zip(&z[1]) {
            assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
        let slot5 = &z[0][5 * LATENT_PER_SLOT..6 * LATENT_PER_SLOT];
        assert!(slot5.iter().all(|v| *v == 0.0), "{slot5:?}");
        assert!(z[0].iter().any(|v| *v != 0.0));
        // The masked slot's hidden state is reset.
        let h2 = h2.to_vec2::<f32>().unwrap();
        assert!(h2[5].iter().all(|v| *v == 0.0));
        assert!(h2[4].iter().any(|v| *v != 0.0));
    }

    #[test]
    fn the_messages_steer_the_action_and_the_memory_carries_over() {
        let (p, vm) = policy();
        let own = random_message(1, 2);
        let mut inbox: [Option<[f32; MESSAGE_DIM]>; MAX_SLOTS] = [None; MAX_SLOTS];
        inbox[2] = Some(own);
        let act = |inbox: &[Option<[f32; MESSAGE_DIM]>; MAX_SLOTS]| {
            let mut mem = MasiaMemory::new().unwrap();
            p.act(&mut mem, &own, inbox).unwrap()
        };
        let alone = act(&inbox);
        assert!(alone.norm() <= 5.0 + 1e-6);
        inbox[0] = Some(random_message(9, 0));
        let told = act(&inbox);
        assert_ne!(alone, told, "a peer's message changes nothing");
        // The same inputs twice with one memory: the second action differs (recurrence).
        let mut mem = MasiaMemory::new().unwrap();
        let first = p.act(&mut mem, &own, &inbox).unwrap();
        let second = p.act(&mut mem, &own, &inbox).unwrap();
        assert_eq!(first, told);
        assert_ne!(first, second);
        // Saved and loaded, the same actions.
        let dir = std::env::temp_dir().join(format!("masia-test-{}", std::process::id()));
        let stem = dir.join("masia");
        let manifest = PolicyManifest {
            kind: MASIA_KIND.into(),
            obs_dim: OBS_DIM,
            hidden: ACTOR_HIDDEN,
            accel_scale: 5.0,
            actor: MASIA_VERSION.into(),
            training: serde_json::json!({}),
            metrics: serde_json::json!({}),
        };
        crate::policy::save(&vm, &manifest, &stem).unwrap();
        let (q, m, _) = load(&stem).unwrap();
        assert_eq!(m, manifest);
        assert_eq!(q.timing, MessageTiming::PreviousTick);
        let mut mem = MasiaMemory::new().unwrap();
        assert_eq!(q.act(&mut mem, &own, &inbox).unwrap(), told);
        // A formation policy's manifest is refused by name.
        let mut other = manifest.clone();
        other.kind = "hybrid".into();
        std::fs::write(
            stem.with_extension("json"),
            serde_json::to_string(&other).unwrap(),
        )
        .unwrap();
        let err = load(&stem).err().unwrap().to_string();
        assert!(err.contains("--method masia"), "{err}");
        // The manifest's actor names the timing the policy was trained with.
        other.kind = MASIA_KIND.into();
        other.actor = MASIA_VERSION_SAME_TICK.into();
        std::fs::write(
            stem.with_extension("json"),
            serde_json::to_string(&other).unwrap(),
        )
        .unwrap();
        assert_eq!(load(&stem).unwrap().0.timing, MessageTiming::SameTick);
        other.actor = "masia-mappo-port-0".into();
        std::fs::write(
            stem.with_extension("json"),
            serde_json::to_string(&other).unwrap(),
        )
        .unwrap();
        let err = load(&stem).err().unwrap().to_string();
        assert!(err.contains("same-tick-messages"), "{err}");
        let _ = std::fs::remove_dir_all(dir);
    }
}
