//! The physical layer of the conventional digital baseline (the paper's "BPG + 5G LDPC",
//! issue 18): transport-block CRC, 5G NR LDPC coding, rate matching and QAM, as TS 38.212
//! and TS 38.211 define them, with a frame API the leader's encoder and every follower's
//! receiver share.
//!
//! Why a crate of its own: the leader encodes and each follower decodes the same frames, the
//! way the `nn` crate holds the neural blocks both sides and the lab share; neither process
//! crate is the right home for it, and the lab's curves and benchmarks use it in memory.
//!
//! # Modules
//! - [`crc`]: CRC24A / CRC16 attachment and check (38.212 5.1, 7.2.1).
//! - [`ldpc`]: base-graph selection (7.2.2), lifting size and filler bits (5.2.2), the
//!   encoder (5.3.2) on `ldpc-toolbox`'s base graphs, and a layered normalised min-sum
//!   decoder with an iteration cap.
//! - [`rate_match`]: circular-buffer bit selection with rv 0 and the bit interleaver
//!   (5.4.2), and their inverse on LLRs.
//! - [`qam`]: Gray 4-QAM / 16-QAM (38.211 5.1.3, 5.1.4) and max-log LLRs.
//! - [`channel`]: the project's SNR definition, AWGN and Rayleigh block fading (a mirror of
//!   `follower::channel`, which cannot be called from here: the follower depends on phy).
//! - [`frame`]: [`frame::FrameCodec`], payload bits -> symbols -> payload bits, for the four
//!   (modulation, rate) pairs and the two budgets (256 channel uses; 4608-bit codewords).
//! - [`curves`]: BER / BLER against SNR and the SNR of a BLER target.
//!
//! # Invariants
//! - Knows nothing of the swarm, images or processes; depends on no project crate.
//! - An SNR means what it means on every other curve of the project: Es/N0 per complex
//!   symbol with unit average symbol energy, noise CN(0, 10^(-SNR/10)).
//! - Decoding never panics on what arrives: wrong lengths, non-finite symbols, a bad noise
//!   variance or channel coefficient are [`PhyError`]s naming the problem; a frame that does
//!   not decode is [`DecodeError::Failed`], never returned as data.
//! - Bits are `u8` 0/1; LLRs are ln P(0)/P(1).

pub mod channel;
pub mod crc;
pub mod curves;
pub mod frame;
pub mod ldpc;
pub mod qam;
pub mod rate_match;

pub use frame::{Budget, CodeRate, FrameCodec, Pair};
pub use qam::Modulation;

/// Bad parameters or bad input to the physical layer.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PhyError {
    /// A buffer has the wrong length.
    #[error("{what}: expected {expected} values, got {got}")]
    Length {
        /// What was passed.
        what: &'static str,
        /// The length required.
        expected: usize,
        /// The length passed.
        got: usize,
    },
    /// A value that must be a bit is not.
    #[error("payload bit at index {index} is {value}, not 0 or 1")]
    NotABit {
        /// Its index.
        index: usize,
        /// Its value.
        value: u8,
    },
    /// A value is NaN or infinite.
    #[error("{what} at index {index} is not finite")]
    NotFinite {
        /// What was passed.
        what: &'static str,
        /// Its index.
        index: usize,
    },
    /// The noise variance is not a finite positive number.
    #[error("noise variance must be finite and > 0, got {0}")]
    NoiseVariance(f64),
    /// The channel coefficient is zero or not finite.
    #[error("channel coefficient must be finite and non-zero, got {re} + {im}i")]
    ChannelCoefficient {
        /// Real part.
        re: f64,
        /// Imaginary part.
        im: f64,
    },
    /// A code block too large for one base graph without segmentation, or empty.
    #[error("code block of {bits} bits: must be 1..={max} (segmentation is not implemented)")]
    CodeBlockSize {
        /// Its size.
        bits: usize,
        /// K_cb of the base graph.
        max: usize,
    },
    /// A lifting size not in Table 5.3.2-1.
    #[error("lifting size {0} is not in TS 38.212 Table 5.3.2-1")]
    LiftingSize(usize),
    /// The base graph does not have 5.3.2's extension structure (a toolbox change).
    #[error("base graph row {row} does not have the structure of TS 38.212 5.3.2")]
    UnexpectedBaseGraph {
        /// The base row.
        row: usize,
    },
    /// The core parity block is singular (it never is for the 5G graphs).
    #[error("core parity block of the base graph at Z = {z} is not invertible")]
    CoreNotInvertible {
        /// Lifting size.
        z: usize,
    },
    /// A rate-matched length that is 0 or not a whole number of symbols.
    #[error(
        "rate-matched length {e} must be > 0 and a multiple of {bits_per_symbol} bits per symbol"
    )]
    RateMatchLength {
        /// E.
        e: usize,
        /// Q_m.
        bits_per_symbol: usize,
    },
    /// A budget that cannot hold a frame.
    #[error("budget: {0}")]
    Budget(String),
    /// A chain's configuration names an unknown modulation, rate or budget.
    #[error("digital chain configuration: {0}")]
    Config(String),
}

/// A received frame that is not returned.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DecodeError {
    /// What arrived is malformed.
    #[error("malformed frame: {0}")]
    Input(#[from] PhyError),
    /// A block failed its syndrome or its CRC: the frame is dropped.
    #[error(
        "block {block} of {blocks} not accepted: {}",
        if *syndrome_ok { "its CRC failed on a codeword the decoder converged to".to_string() }
        else { format!("no codeword after {iterations} iterations") }
    )]
    Failed {
        /// The first failing block.
        block: usize,
        /// Blocks in the frame.
        blocks: usize,
        /// Whether the syndrome was satisfied.
        syndrome_ok: bool,
        /// Iterations the decoder ran on it.
        iterations: usize,
    },
}
