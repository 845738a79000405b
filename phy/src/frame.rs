//! The digital broadcast's frame: payload bits -> CRC -> LDPC -> rate matching -> QAM
//! symbols, and back, for one (modulation, code rate) pair and one budget.
//!
//! Each transport block is one code block (B <= K_cb, so C = 1 and no segmentation); a frame
//! of the paper's code lengths holds one or more such blocks back to back, each with its own
//! CRC. A frame decodes only if every block passes both the syndrome and its CRC.

use crate::crc::CrcKind;
use crate::ldpc::{BaseGraph, CodeParams, LayeredDecoder, LdpcCode, MAX_ITERATIONS};
use crate::qam::Modulation;
use crate::rate_match::{output_len, RateMatcher};
use crate::{DecodeError, PhyError};
use num_complex::Complex;

/// The paper's codeword length (its (1536, 4608) and (3072, 4608) codes).
pub const PAPER_CODEWORD_BITS: usize = 4608;

/// The semantic scheme's channel uses per frame (512 real values = 256 complex symbols).
pub const SEMANTIC_CHANNEL_USES: usize = 256;

/// The code rates of the paper.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CodeRate {
    /// 1/3.
    OneThird,
    /// 2/3.
    TwoThirds,
}

impl CodeRate {
    /// (numerator, denominator).
    pub fn fraction(self) -> (usize, usize) {
        match self {
            Self::OneThird => (1, 3),
            Self::TwoThirds => (2, 3),
        }
    }

    /// The rate as a number.
    pub fn value(self) -> f64 {
        let (n, d) = self.fraction();
        n as f64 / d as f64
    }

    /// "1/3" or "2/3".
    pub fn label(self) -> &'static str {
        match self {
            Self::OneThird => "1/3",
            Self::TwoThirds => "2/3",
        }
    }

    /// The rate a [`Self::label`] names.
    pub fn from_label(label: &str) -> Result<Self, PhyError> {
        [Self::OneThird, Self::TwoThirds]
            .into_iter()
            .find(|r| r.label() == label)
            .ok_or_else(|| PhyError::Config(format!("code rate {label:?}: known 1/3 and 2/3")))
    }
}

/// A (modulation, code rate) pair.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Pair {
    /// QAM order.
    pub modulation: Modulation,
    /// LDPC code rate (code-block bits B over rate-matched bits E).
    pub rate: CodeRate,
}

impl Pair {
    /// The paper's four pairs.
    pub const ALL: [Pair; 4] = [
        Pair {
            modulation: Modulation::Qam4,
            rate: CodeRate::OneThird,
        },
        Pair {
            modulation: Modulation::Qam4,
            rate: CodeRate::TwoThirds,
        },
        Pair {
            modulation: Modulation::Qam16,
            rate: CodeRate::OneThird,
        },
        Pair {
            modulation: Modulation::Qam16,
            rate: CodeRate::TwoThirds,
        },
    ];

    /// The pair of a QAM order (4 or 16) and a rate label ("1/3", "2/3"), as configs name
    /// them.
    pub fn from_config(qam_order: u32, rate: &str) -> Result<Self, PhyError> {
        let modulation = match qam_order {
            4 => Modulation::Qam4,
            16 => Modulation::Qam16,
            q => return Err(PhyError::Config(format!("QAM order {q}: known 4 and 16"))),
        };
        Ok(Self {
            modulation,
            rate: CodeRate::from_label(rate)?,
        })
    }

    /// "4-QAM 1/3" and so on.
    pub fn label(&self) -> String {
        let m = match self.modulation {
            Modulation::Qam4 => "4-QAM",
            Modulation::Qam16 => "16-QAM",
        };
        format!("{m} {}", self.rate.label())
    }
}

/// How many channel uses a frame may take.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Budget {
    /// A fixed number of complex channel uses (the semantic scheme's 256: equal bandwidth),
    /// one code block filling them at the pair's rate.
    ChannelUses(usize),
    /// The paper's code lengths: `codewords` blocks of 4608 rate-matched bits each, at
    /// B = 1536 (rate 1/3) or 3072 (rate 2/3) code-block bits, in as many channel uses as
    /// that takes.
    PaperCodewords(usize),
}

impl Budget {
    /// Equal bandwidth with the semantic scheme.
    pub const EQUAL_BANDWIDTH: Budget = Budget::ChannelUses(SEMANTIC_CHANNEL_USES);

    /// The budget a config names: "equal-bandwidth" ([`Self::EQUAL_BANDWIDTH`]) or "paper"
    /// (one 4608-bit codeword).
    pub fn from_config(name: &str) -> Result<Self, PhyError> {
        match name {
            "equal-bandwidth" => Ok(Self::EQUAL_BANDWIDTH),
            "paper" => Ok(Self::PaperCodewords(1)),
            other => Err(PhyError::Config(format!(
                "budget {other:?}: known equal-bandwidth and paper"
            ))),
        }
    }

    /// Short name for files and labels.
    pub fn name(&self) -> String {
        match self {
            Self::ChannelUses(u) => format!("{u}-uses"),
            Self::PaperCodewords(c) => format!("{c}x4608"),
        }
    }
}

/// The outcome of one code block of a received frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BlockOutcome {
    /// Every parity check satisfied.
    pub syndrome_ok: bool,
    /// The transport block's CRC passed.
    pub crc_ok: bool,
    /// Decoder iterations.
    pub iterations: usize,
}

impl BlockOutcome {
    /// Accepted: syndrome and CRC both pass.
    pub fn ok(&self) -> bool {
        self.syndrome_ok && self.crc_ok
    }
}

/// A received frame's hard decisions, accepted or not (what a BER count needs).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FrameDecoding {
    /// The payload bits as decoded, wrong ones included.
    pub payload: Vec<u8>,
    /// One outcome per code block.
    pub blocks: Vec<BlockOutcome>,
}

/// The transmitter and receiver of one pair and budget.
#[derive(Debug, Clone)]
pub struct FrameCodec {
    pair: Pair,
    budget: Budget,
    blocks: usize,
    payload_per_block: usize,
    crc: CrcKind,
    code: LdpcCode,
    rate_matcher: RateMatcher,
    decoder: LayeredDecoder,
}

impl FrameCodec {
    /// The chain of `pair` within `budget`. Code-block bits B = floor(E R) where E is the
    /// rate-matched length, so the code rate is the pair's up to rounding; payload
    /// A = B - L with the CRC length L of TS 38.212 7.2.1.
    pub fn new(pair: Pair, budget: Budget) -> Result<Self, PhyError> {
        let qm = pair.modulation.bits_per_symbol();
        let (blocks, e) = match budget {
            Budget::ChannelUses(uses) => (1, output_len(uses * qm, qm)),
            Budget::PaperCodewords(c) => (c, PAPER_CODEWORD_BITS),
        };
        if blocks == 0 {
            return Err(PhyError::Budget(
                "a frame needs at least one codeword".into(),
            ));
        }
        let (num, den) = pair.rate.fraction();
        let b = e * num / den;
        // 7.2.1 picks L by the payload A = B - L; with CRC16 A = B - 16.
        let crc = CrcKind::for_payload(b.saturating_sub(16));
        let payload_per_block = b
            .checked_sub(crc.parity_len())
            .filter(|&a| a > 0)
            .ok_or_else(|| {
                PhyError::Budget(format!(
                    "{e} coded bits leave no room for a payload at rate {}",
                    pair.rate.label()
                ))
            })?;
        let base_graph = BaseGraph::select(payload_per_block, b as f64 / e as f64);
        let code = LdpcCode::new(CodeParams::new(base_graph, b)?)?;
        let rate_matcher = RateMatcher::new(code.params(), e, qm)?;
        let decoder = code.decoder(rate_matcher.decoder_rows());
        Ok(Self {
            pair,
            budget,
            blocks,
            payload_per_block,
            crc,
            code,
            rate_matcher,
            decoder,
        })
    }

    /// The pair.
    pub fn pair(&self) -> Pair {
        self.pair
    }

    /// The budget.
    pub fn budget(&self) -> Budget {
        self.budget
    }

    /// This chain as the digital frames' preamble names it (the wire type lives in
    /// `ipc_types`, which knows nothing of the physical layer).
    pub fn chain_id(&self) -> ipc_types::digital::ChainId {
        use ipc_types::digital::{BudgetKind, ChainId};
        let (kind, budget) = match self.budget {
            Budget::ChannelUses(u) => (BudgetKind::ChannelUses, u),
            Budget::PaperCodewords(c) => (BudgetKind::Codewords, c),
        };
        ChainId::new(
            self.pair.modulation.bits_per_symbol(),
            self.pair.rate.fraction(),
            kind,
            budget,
        )
    }

    /// Payload bits a frame carries (what [`Self::encode`] takes).
    pub fn payload_bits(&self) -> usize {
        self.blocks * self.payload_per_block
    }

    /// Code blocks per frame.
    pub fn blocks(&self) -> usize {
        self.blocks
    }

    /// Payload bits per code block (A).
    pub fn payload_per_block(&self) -> usize {
        self.payload_per_block
    }

    /// The code's sizes.
    pub fn code_params(&self) -> &CodeParams {
        self.code.params()
    }

    /// The CRC each block carries.
    pub fn crc(&self) -> CrcKind {
        self.crc
    }

    /// Rate-matched bits per block (E).
    pub fn coded_bits_per_block(&self) -> usize {
        self.rate_matcher.len()
    }

    /// Complex channel uses per frame.
    pub fn channel_uses(&self) -> usize {
        self.blocks * self.rate_matcher.len() / self.pair.modulation.bits_per_symbol()
    }

    /// Channel bandwidth ratio against a 64 x 64 source image (4096 pixels), the semantic
    /// scheme's 1/16 being 256 / 4096.
    pub fn bandwidth_ratio(&self) -> f64 {
        self.channel_uses() as f64 / 4096.0
    }

    /// Check rows the decoder runs over (the untransmitted extension rows left out).
    pub fn decoder_rows(&self) -> usize {
        self.decoder.row_count()
    }

    /// The frame's symbols for exactly [`Self::payload_bits`] bits, each 0 or 1:
    /// [`Self::modulate`] of [`Self::encode_bits`].
    pub fn encode(&self, payload: &[u8]) -> Result<Vec<Complex<f64>>, PhyError> {
        Ok(self.modulate(&self.encode_bits(payload)?))
    }

    /// Rate-matched coded bits of the whole frame ([`Self::coded_bits`] of them, block after
    /// block): what goes on the air before modulation, and what the leader broadcasts.
    pub fn encode_bits(&self, payload: &[u8]) -> Result<Vec<u8>, PhyError> {
        if payload.len() != self.payload_bits() {
            return Err(PhyError::Length {
                what: "payload",
                expected: self.payload_bits(),
                got: payload.len(),
            });
        }
        if let Some(index) = payload.iter().position(|&b| b > 1) {
            return Err(PhyError::NotABit {
                index,
                value: payload[index],
            });
        }
        let mut coded = Vec::with_capacity(self.coded_bits());
        for chunk in payload.chunks_exact(self.payload_per_block) {
            let block = self.crc.attach(chunk);
            let word = self.code.encode(&block)?;
            coded.extend(self.rate_matcher.transmit(&word)?);
        }
        Ok(coded)
    }

    /// Rate-matched bits per frame: [`Self::channel_uses`] times the bits per symbol.
    pub fn coded_bits(&self) -> usize {
        self.blocks * self.rate_matcher.len()
    }

    /// Maps coded bits (0/1, a whole number of symbols) to the pair's QAM symbols.
    pub fn modulate(&self, coded: &[u8]) -> Vec<Complex<f64>> {
        self.pair.modulation.modulate(coded)
    }

    /// Decodes equalised symbols y / h, received through a channel with coefficient `h`
    /// (1 for AWGN) and complex noise of variance `noise_variance` per symbol before
    /// equalisation; the payload if every block passes.
    pub fn decode(
        &self,
        equalised: &[Complex<f64>],
        h: Complex<f64>,
        noise_variance: f64,
    ) -> Result<Vec<u8>, DecodeError> {
        let decoding = self.decode_soft(equalised, h, noise_variance)?;
        if let Some((block, outcome)) = decoding.blocks.iter().enumerate().find(|(_, o)| !o.ok()) {
            return Err(DecodeError::Failed {
                block,
                blocks: self.blocks,
                syndrome_ok: outcome.syndrome_ok,
                iterations: outcome.iterations,
            });
        }
        Ok(decoding.payload)
    }

    /// [`Self::decode`] without the verdict: every block's hard decisions and outcome.
    pub fn decode_soft(
        &self,
        equalised: &[Complex<f64>],
        h: Complex<f64>,
        noise_variance: f64,
    ) -> Result<FrameDecoding, PhyError> {
        if equalised.len() != self.channel_uses() {
            return Err(PhyError::Length {
                what: "received symbols",
                expected: self.channel_uses(),
                got: equalised.len(),
            });
        }
        if let Some(index) = equalised
            .iter()
            .position(|y| !(y.re.is_finite() && y.im.is_finite()))
        {
            return Err(PhyError::NotFinite {
                what: "received symbol",
                index,
            });
        }
        if !(noise_variance.is_finite() && noise_variance > 0.0) {
            return Err(PhyError::NoiseVariance(noise_variance));
        }
        let fade = h.norm_sqr();
        if !(fade.is_finite() && fade > 0.0) {
            return Err(PhyError::ChannelCoefficient { re: h.re, im: h.im });
        }
        // Zero forcing: y / h = x + n / h, noise variance N0 / |h|^2.
        let equalised_variance = noise_variance / fade;
        let per_block = self.rate_matcher.len() / self.pair.modulation.bits_per_symbol();
        let k_prime = self.code.params().k_prime;
        let mut payload = Vec::with_capacity(self.payload_bits());
        let mut blocks = Vec::with_capacity(self.blocks);
        for symbols in equalised.chunks_exact(per_block) {
            let llrs = self.pair.modulation.demodulate(symbols, equalised_variance);
            let full = self.rate_matcher.receive(&llrs)?;
            let out = self.decoder.decode(&full, MAX_ITERATIONS)?;
            let block = &out.bits[..k_prime];
            payload.extend_from_slice(&block[..self.payload_per_block]);
            blocks.push(BlockOutcome {
                syndrome_ok: out.syndrome_ok,
                crc_ok: self.crc.check(block),
                iterations: out.iterations,
            });
        }
        Ok(FrameDecoding { payload, blocks })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::channel::{awgn, noise_variance};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_bits(rng: &mut ChaCha8Rng, n: usize) -> Vec<u8> {
        (0..n).map(|_| rng.random_range(0..2u8)).collect()
    }

    #[test]
    fn equal_bandwidth_frames_have_the_issue_s_sizes() {
        // B = 170 / 341 / 341 / 682 code-block bits in 256 channel uses.
        for (pair, b) in Pair::ALL.iter().zip([170, 341, 341, 682]) {
            let codec = FrameCodec::new(*pair, Budget::EQUAL_BANDWIDTH).unwrap();
            assert_eq!(codec.code_params().k_prime, b, "{}", pair.label());
            assert_eq!(codec.payload_bits(), b - 16);
            assert_eq!(codec.channel_uses(), 256);
            assert_eq!(codec.code_params().base_graph, BaseGraph::Bg2);
        }
    }

    #[test]
    fn paper_frames_use_4608_bit_codewords() {
        for (pair, b, uses) in [
            (Pair::ALL[0], 1536, 2304),
            (Pair::ALL[1], 3072, 2304),
            (Pair::ALL[2], 1536, 1152),
            (Pair::ALL[3], 3072, 1152),
        ] {
            let codec = FrameCodec::new(pair, Budget::PaperCodewords(2)).unwrap();
            assert_eq!(codec.code_params().k_prime, b);
            assert_eq!(codec.coded_bits_per_block(), 4608);
            assert_eq!(codec.channel_uses(), 2 * uses);
            assert_eq!(codec.payload_bits(), 2 * (b - 16));
        }
        assert!(FrameCodec::new(Pair::ALL[0], Budget::PaperCodewords(0)).is_err());
        assert!(FrameCodec::new(Pair::ALL[0], Budget::ChannelUses(10)).is_err());
    }

    #[test]
    fn every_pair_round_trips_at_high_snr_and_fails_by_crc_at_very_low_snr() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for budget in [Budget::EQUAL_BANDWIDTH, Budget::PaperCodewords(2)] {
            for pair in Pair::ALL {
                let codec = FrameCodec::new(pair, budget).unwrap();
                let payload = random_bits(&mut rng, codec.payload_bits());
                let x = codec.encode(&payload).unwrap();
                assert_eq!(x.len(), codec.channel_uses());
                // 20 dB: noise far below the 16-QAM spacing; the channel's errors vanish.
                let (y, h) = awgn(&x, 20.0, &mut rng);
                let back = codec.decode(&y, h, noise_variance(20.0)).unwrap();
                assert_eq!(back, payload, "{} {}", pair.label(), budget.name());
                // -10 dB: hopeless; every block is reported failed, never returned.
                let (y, h) = awgn(&x, -10.0, &mut rng);
                match codec.decode(&y, h, noise_variance(-10.0)) {
                    Err(DecodeError::Failed { block: 0, .. }) => {}
                    other => panic!("{} at -10 dB: {other:?}", pair.label()),
                }
                let soft = codec.decode_soft(&y, h, noise_variance(-10.0)).unwrap();
                assert!(soft.blocks.iter().all(|b| !b.crc_ok));
            }
        }
    }

    #[test]
    fn moderate_noise_is_corrected_by_the_code_not_by_luck() {
        // 4-QAM 1/3 at 1 dB: the raw channel flips several percent of the bits, the
        // decoder returns the payload.
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let codec = FrameCodec::new(Pair::ALL[0], Budget::PaperCodewords(1)).unwrap();
        let payload = random_bits(&mut rng, codec.payload_bits());
        let x = codec.encode(&payload).unwrap();
        let (y, h) = awgn(&x, 1.0, &mut rng);
        let raw_errors = y
            .iter()
            .zip(&x)
            .filter(|(a, b)| (a.re < 0.0) != (b.re < 0.0) || (a.im < 0.0) != (b.im < 0.0))
            .count();
        assert!(raw_errors > 100, "raw symbol errors {raw_errors}");
        assert_eq!(codec.decode(&y, h, noise_variance(1.0)).unwrap(), payload);
    }

    #[test]
    fn bad_input_is_an_error_naming_the_problem() {
        let codec = FrameCodec::new(Pair::ALL[3], Budget::EQUAL_BANDWIDTH).unwrap();
        let n = codec.payload_bits();
        let err = codec.encode(&vec![0; n - 1]).unwrap_err().to_string();
        assert!(
            err.contains("payload") && err.contains(&n.to_string()),
            "{err}"
        );
        assert!(codec.encode(&vec![0; n + 1]).is_err());
        let mut bits = vec![0; n];
        bits[9] = 2;
        assert!(codec
            .encode(&bits)
            .unwrap_err()
            .to_string()
            .contains("index 9"));
        let x = codec.encode(&vec![1; n]).unwrap();
        let one = Complex::new(1.0, 0.0);
        // Truncated and oversized frames.
        assert!(matches!(
            codec.decode(&x[1..], one, 0.1),
            Err(DecodeError::Input(PhyError::Length { .. }))
        ));
        let mut long = x.clone();
        long.push(one);
        assert!(codec.decode(&long, one, 0.1).is_err());
        // Corrupted: NaN symbols, bad noise or channel.
        let mut nan = x.clone();
        nan[17].im = f64::NAN;
        let err = codec.decode(&nan, one, 0.1).unwrap_err().to_string();
        assert!(err.contains("17"), "{err}");
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert!(codec.decode(&x, one, bad).is_err());
        }
        assert!(codec.decode(&x, Complex::new(0.0, 0.0), 0.1).is_err());
        assert!(codec.decode(&x, Complex::new(f64::NAN, 0.0), 0.1).is_err());
        // Symbols that are finite but garbage decode to a CRC failure, not a panic.
        let garbage: Vec<Complex<f64>> = (0..x.len())
            .map(|i| Complex::new((i % 7) as f64 * 1e6, -1e-9))
            .collect();
        assert!(matches!(
            codec.decode(&garbage, one, 0.1),
            Err(DecodeError::Failed { .. })
        ));
    }

    #[test]
    fn rayleigh_with_known_h_decodes_like_awgn_at_the_faded_snr() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let codec = FrameCodec::new(Pair::ALL[2], Budget::EQUAL_BANDWIDTH).unwrap();
        let payload = random_bits(&mut rng, codec.payload_bits());
        let x = codec.encode(&payload).unwrap();
        // A deep fade (|h|^2 = 0.01) at 30 dB is 10 dB after equalisation: decodable.
        let h = Complex::new(0.06, -0.08);
        let sigma = (noise_variance(30.0) / 2.0).sqrt();
        let y: Vec<Complex<f64>> = x
            .iter()
            .map(|&s| {
                let n = Complex::new(rng.random::<f64>() - 0.5, rng.random::<f64>() - 0.5)
                    * sigma
                    * 12f64.sqrt();
                (h * s + n) / h
            })
            .collect();
        assert_eq!(codec.decode(&y, h, noise_variance(30.0)).unwrap(), payload);
        // The same symbols decoded as if unfaded (wrong CSI) overstate the LLRs but keep
        // their signs: still a valid call, never a panic.
        let _ = codec.decode(&y, Complex::new(1.0, 0.0), noise_variance(30.0));
    }
}
