//! 5G NR LDPC coding of one code block, TS 38.212 5.2.2 and 5.3.2, with a layered
//! normalised min-sum decoder.
//!
//! The base graphs BG1/BG2 and their shift tables come from `ldpc-toolbox` (its
//! `codes::nr5g`, Tables 5.3.2-2/3 lifted for every Z of Table 5.3.2-1). What it lacks is
//! written here: base-graph selection, the lifting size, filler bits, an encoder that uses
//! the graphs' structure (the toolbox's generic encoder reduces the whole H to a dense
//! generator: for BG2 at Z = 320 Gaussian elimination on 13440 x 16640 bits, some 10^12
//! operations, then a 43 MB matrix product per codeword), and a normalised min-sum
//! decoder (the toolbox has exact and min*-approximating belief propagation, whose check
//! updates are quadratic in the row weight, but no normalised min-sum).
//!
//! Bits are `u8` 0/1; LLRs are ln P(0)/P(1), positive for a 0.

use crate::PhyError;
use clap::ValueEnum;
use ldpc_toolbox::codes::nr5g;
use ldpc_toolbox::sparse::SparseMatrix;

/// Columns of each base graph that are not extension parity (TS 38.212 5.3.2: BG1 has 22
/// information columns, BG2 10, then 4 core parity columns each).
const CORE_PARITY_COLUMNS: usize = 4;

/// The decoder's iteration cap: each iteration is one pass over every layer. Layered
/// scheduling converges in about half the iterations of flooding, so 20 layered match the
/// 40 or so flooding iterations of typical 5G NR link simulations.
pub const MAX_ITERATIONS: usize = 20;

/// Iterations without a new lowest count of unsatisfied checks after which the decoder
/// gives a frame up before the cap: a frame far below the code's threshold wanders instead
/// of converging, and its 20 iterations would cost a follower 2-3 ms for nothing (a
/// stopping rule of this kind is common in practical decoders; its cost in BLER is
/// measured in docs/experiments/digital.md).
pub const STALL_ITERATIONS: usize = 5;

/// Normalisation of the min-sum check messages. Min-sum overestimates the sum-product
/// magnitudes; 0.75 is the usual factor for the 5G base graphs (Chen, Fossorier et al.,
/// "Reduced-complexity decoding of LDPC codes", IEEE Trans. Commun. 2005, for the method).
pub const MIN_SUM_NORMALISATION: f32 = 0.75;

/// LLR given to filler bits: they are known zeros (TS 38.212 5.3.2, c_k = <NULL> encodes as
/// 0), beyond any channel LLR (the decoder saturates it at its fixed-point limit).
pub const FILLER_LLR: f32 = 1.0e4;

/// A 5G NR LDPC base graph.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BaseGraph {
    /// Base graph 1: 46 x 68, K = 22 Z.
    Bg1,
    /// Base graph 2: 42 x 52, K = 10 Z.
    Bg2,
}

impl BaseGraph {
    /// TS 38.212 7.2.2 (identical to 6.2.2 for UL-SCH): base graph 2 if A <= 292, or if
    /// A <= 3824 and R <= 0.67, or if R <= 0.25; base graph 1 otherwise. `payload_bits` is
    /// the transport block size A, `rate` the target code rate R.
    pub fn select(payload_bits: usize, rate: f64) -> Self {
        if payload_bits <= 292 || (payload_bits <= 3824 && rate <= 0.67) || rate <= 0.25 {
            Self::Bg2
        } else {
            Self::Bg1
        }
    }

    /// Information columns of the base graph (K_b in the K = K_b Z of 5.3.2: 22 or 10).
    pub fn info_columns(self) -> usize {
        match self {
            Self::Bg1 => 22,
            Self::Bg2 => 10,
        }
    }

    /// All columns of the base graph (68 or 52).
    pub fn columns(self) -> usize {
        match self {
            Self::Bg1 => 68,
            Self::Bg2 => 52,
        }
    }

    /// Maximum code block size K_cb (5.2.2: 8448 or 3840).
    pub fn max_code_block(self) -> usize {
        match self {
            Self::Bg1 => 8448,
            Self::Bg2 => 3840,
        }
    }

    /// K_b of 5.2.2: the number of information columns the lifting size must fill.
    fn kb_for(self, code_block_bits: usize) -> usize {
        match self {
            Self::Bg1 => 22,
            Self::Bg2 if code_block_bits > 640 => 10,
            Self::Bg2 if code_block_bits > 560 => 9,
            Self::Bg2 if code_block_bits > 192 => 8,
            Self::Bg2 => 6,
        }
    }

    fn toolbox(self) -> nr5g::BaseGraph {
        match self {
            Self::Bg1 => nr5g::BaseGraph::BG1,
            Self::Bg2 => nr5g::BaseGraph::BG2,
        }
    }
}

/// Every lifting size of TS 38.212 Table 5.3.2-1, ascending.
pub fn lifting_sizes() -> Vec<usize> {
    let mut sizes: Vec<usize> = nr5g::LiftingSize::value_variants()
        .iter()
        .map(|&z| usize::from(z))
        .collect();
    sizes.sort_unstable();
    sizes
}

fn toolbox_lifting(z: usize) -> Option<nr5g::LiftingSize> {
    nr5g::LiftingSize::value_variants()
        .iter()
        .copied()
        .find(|&l| usize::from(l) == z)
}

/// The sizes of one code block (TS 38.212 5.2.2 with C = 1, 5.3.2).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CodeParams {
    /// Base graph.
    pub base_graph: BaseGraph,
    /// Lifting size Z.
    pub z: usize,
    /// Code block bits K' (transport block with its CRC; filler bits follow it).
    pub k_prime: usize,
    /// K = 22 Z or 10 Z: K' plus the filler bits.
    pub k: usize,
    /// N = 66 Z or 50 Z: the encoded bits d after the first 2 Z are dropped.
    pub n: usize,
}

impl CodeParams {
    /// One code block of `code_block_bits` = B (no segmentation: B <= K_cb, so C = 1, no
    /// code-block CRC and K' = B, 5.2.2), lifting size the smallest Z of Table 5.3.2-1 with
    /// K_b Z >= K'.
    pub fn new(base_graph: BaseGraph, code_block_bits: usize) -> Result<Self, PhyError> {
        if code_block_bits == 0 || code_block_bits > base_graph.max_code_block() {
            return Err(PhyError::CodeBlockSize {
                bits: code_block_bits,
                max: base_graph.max_code_block(),
            });
        }
        let kb = base_graph.kb_for(code_block_bits);
        let z = lifting_sizes()
            .into_iter()
            .find(|&z| kb * z >= code_block_bits)
            .ok_or(PhyError::CodeBlockSize {
                bits: code_block_bits,
                max: base_graph.max_code_block(),
            })?;
        Ok(Self {
            base_graph,
            z,
            k_prime: code_block_bits,
            k: base_graph.info_columns() * z,
            n: (base_graph.columns() - 2) * z,
        })
    }

    /// Filler bits F = K - K'.
    pub fn filler(&self) -> usize {
        self.k - self.k_prime
    }

    /// Length of the full codeword before the first 2 Z are dropped (68 Z or 52 Z), the
    /// decoder's variable count.
    pub fn full_len(&self) -> usize {
        self.base_graph.columns() * self.z
    }

    /// The lifted parity-check matrix H, as the toolbox builds it.
    pub fn parity_check(&self) -> Result<SparseMatrix, PhyError> {
        let lifting = toolbox_lifting(self.z).ok_or(PhyError::LiftingSize(self.z))?;
        Ok(self.base_graph.toolbox().h(lifting))
    }
}

/// One lifted 5G NR LDPC code: its base graph's (column, shift) entries, the inverse of its
/// core parity part, and the encoder and decoder built on them.
#[derive(Debug, Clone)]
pub struct LdpcCode {
    params: CodeParams,
    /// Base row j: (base column, cyclic shift) of each non-zero block, from the toolbox's H.
    base_rows: Vec<Vec<(usize, usize)>>,
    /// Inverse over GF(2) of the 4Z x 4Z block of H at the core rows and core parity
    /// columns, rows bit-packed.
    core_inverse: Vec<Vec<u64>>,
}

impl LdpcCode {
    /// The code of `params`, its base graph read from the toolbox's lifted H.
    pub fn new(params: CodeParams) -> Result<Self, PhyError> {
        let z = params.z;
        let h = params.parity_check()?;
        let base_rows: Vec<Vec<(usize, usize)>> = (0..h.num_rows() / z)
            .map(|j| {
                // Block (j, k) with shift v puts row j Z + 0 at column k Z + v.
                let mut row: Vec<(usize, usize)> =
                    h.iter_row(j * z).map(|&c| (c / z, c % z)).collect();
                row.sort_unstable();
                row
            })
            .collect();
        let code = Self {
            params,
            base_rows,
            core_inverse: Vec::new(),
        };
        code.check_extension_structure()?;
        let core_inverse =
            invert_gf2(&code.core_block()).ok_or(PhyError::CoreNotInvertible { z: params.z })?;
        Ok(Self {
            core_inverse,
            ..code
        })
    }

    /// The code's sizes.
    pub fn params(&self) -> &CodeParams {
        &self.params
    }

    /// Base rows of the graph (46 or 42).
    pub fn base_row_count(&self) -> usize {
        self.base_rows.len()
    }

    fn first_parity_column(&self) -> usize {
        self.params.base_graph.info_columns()
    }

    /// 5.3.2's graphs have an identity block (shift 0) at extension parity column
    /// `info + j` of base row j >= 4 and no other parity column beyond the core in that row,
    /// which is what lets each extension parity bit be computed from one row.
    fn check_extension_structure(&self) -> Result<(), PhyError> {
        let ext_start = self.first_parity_column() + CORE_PARITY_COLUMNS;
        for (j, row) in self.base_rows.iter().enumerate() {
            let beyond: Vec<&(usize, usize)> = row.iter().filter(|e| e.0 >= ext_start).collect();
            let expected = if j < CORE_PARITY_COLUMNS {
                beyond.is_empty()
            } else {
                beyond == [&(self.first_parity_column() + j, 0)]
            };
            if !expected {
                return Err(PhyError::UnexpectedBaseGraph { row: j });
            }
        }
        Ok(())
    }

    /// The 4Z x 4Z block of H on the core rows and core parity columns, rows bit-packed.
    fn core_block(&self) -> Vec<Vec<u64>> {
        let z = self.params.z;
        let size = CORE_PARITY_COLUMNS * z;
        let first = self.first_parity_column();
        let mut rows = vec![vec![0u64; size.div_ceil(64)]; size];
        for (j, base) in self.base_rows.iter().take(CORE_PARITY_COLUMNS).enumerate() {
            for &(k, shift) in base.iter().filter(|e| (first..first + 4).contains(&e.0)) {
                for i in 0..z {
                    let col = (k - first) * z + (i + shift) % z;
                    rows[j * z + i][col / 64] ^= 1 << (col % 64);
                }
            }
        }
        rows
    }

    /// Encodes K' code-block bits into the full codeword of 68 Z or 52 Z bits (filler
    /// positions K'..K hold 0; TS 38.212 5.3.2 then drops the first 2 Z, see
    /// [`crate::rate_match`]).
    pub fn encode(&self, block: &[u8]) -> Result<Vec<u8>, PhyError> {
        let p = &self.params;
        if block.len() != p.k_prime {
            return Err(PhyError::Length {
                what: "code block",
                expected: p.k_prime,
                got: block.len(),
            });
        }
        let z = p.z;
        let info_cols = self.first_parity_column();
        let mut word = vec![0u8; p.full_len()];
        word[..p.k_prime].copy_from_slice(block);
        // Core: H_core_info s + H_core_parity p = 0, so p = H_core_parity^-1 (H_core_info s).
        let size = CORE_PARITY_COLUMNS * z;
        let mut lambda = vec![0u64; size.div_ceil(64)];
        for (j, base) in self.base_rows.iter().take(CORE_PARITY_COLUMNS).enumerate() {
            for i in 0..z {
                let bit = base
                    .iter()
                    .filter(|e| e.0 < info_cols)
                    .fold(0u8, |acc, &(k, shift)| acc ^ word[k * z + (i + shift) % z]);
                let r = j * z + i;
                lambda[r / 64] |= u64::from(bit) << (r % 64);
            }
        }
        for (r, inverse_row) in self.core_inverse.iter().enumerate() {
            let ones: u32 = inverse_row
                .iter()
                .zip(&lambda)
                .map(|(a, b)| (a & b).count_ones())
                .sum();
            word[info_cols * z + r] = (ones & 1) as u8;
        }
        // Extension: row j >= 4 holds its own parity column (identity) and earlier columns.
        for (j, base) in self.base_rows.iter().enumerate().skip(CORE_PARITY_COLUMNS) {
            let own = info_cols + j;
            for i in 0..z {
                word[own * z + i] = base
                    .iter()
                    .filter(|e| e.0 != own)
                    .fold(0u8, |acc, &(k, shift)| acc ^ word[k * z + (i + shift) % z]);
            }
        }
        Ok(word)
    }

    /// A decoder that uses the core rows and the extension rows up to base row
    /// `base_rows - 1`: rows whose extension parity bit is never transmitted carry no
    /// information (their degree-1 variable has LLR 0) and are left out.
    pub fn decoder(&self, base_rows: usize) -> LayeredDecoder {
        let used = base_rows.clamp(CORE_PARITY_COLUMNS, self.base_rows.len());
        let layers = self.base_rows[..used].to_vec();
        let max_row_weight = layers.iter().map(Vec::len).max().unwrap_or(0);
        LayeredDecoder {
            z: self.params.z,
            variable_count: self.params.full_len(),
            layers,
            max_row_weight,
        }
    }
}

/// Gauss-Jordan inverse over GF(2) of a square matrix with bit-packed rows; `None` if it is
/// singular.
fn invert_gf2(matrix: &[Vec<u64>]) -> Option<Vec<Vec<u64>>> {
    let n = matrix.len();
    let words = n.div_ceil(64);
    let mut left: Vec<Vec<u64>> = matrix.to_vec();
    let mut right: Vec<Vec<u64>> = (0..n)
        .map(|i| {
            let mut row = vec![0u64; words];
            row[i / 64] |= 1 << (i % 64);
            row
        })
        .collect();
    for col in 0..n {
        let (w, b) = (col / 64, 1u64 << (col % 64));
        let pivot = (col..n).find(|&r| left[r][w] & b != 0)?;
        left.swap(col, pivot);
        right.swap(col, pivot);
        let (pivot_left, pivot_right) = (left[col].clone(), right[col].clone());
        for r in 0..n {
            if r == col || left[r][w] & b == 0 {
                continue;
            }
            // Columns below `col` are already zero in the pivot row's left part.
            for (x, y) in left[r][w..].iter_mut().zip(&pivot_left[w..]) {
                *x ^= y;
            }
            for (x, y) in right[r].iter_mut().zip(&pivot_right) {
                *x ^= y;
            }
        }
    }
    Some(right)
}

/// What one decoding attempt ended with.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DecodeOutcome {
    /// Hard decisions on every variable (68 Z or 52 Z bits).
    pub bits: Vec<u8>,
    /// Every used parity check is satisfied.
    pub syndrome_ok: bool,
    /// Iterations run (0 when the channel's hard decisions already satisfied every check).
    pub iterations: usize,
}

/// Layered normalised min-sum over the used base rows of a lifted H (Hocevar's layered
/// schedule: one base row's Z check rows are one layer, updated together), in 16-bit fixed
/// point.
///
/// Each block of a base row is a cyclic shift of Z consecutive variables, so a layer works
/// on whole Z-long slices (two contiguous runs per block, split at the shift) with no index
/// lists, and the compiler vectorises these loops. Fixed point because 16-bit lanes are
/// twice as many per vector as `f32` ones and saturating adds are one instruction; with the
/// AVX2 build of the same loops (chosen at run time) that is what brings a 4608-bit frame
/// near its threshold under a millisecond (`cargo bench -p phy --bench decode`).
#[derive(Debug, Clone)]
pub struct LayeredDecoder {
    z: usize,
    variable_count: usize,
    /// (base column, shift) of each block of each used base row.
    layers: Vec<Vec<(usize, usize)>>,
    max_row_weight: usize,
}

/// Fixed-point units per unit of LLR. Min-sum is invariant to the LLR scale, so the scale
/// only sets the resolution near 0 (1/16) and where LLRs saturate (+-2048, far beyond
/// where any frame still needs iterations; filler bits, [`FILLER_LLR`], sit there).
pub const LLR_SCALE: f32 = 16.0;

/// Magnitudes start at 2^15 (every i16's magnitude is at most that), so 0.75 of any
/// magnitude fits an i16.
const MAGNITUDE_CAP: u16 = 1 << 15;

/// Per-layer scratch of one decoding, sized once per call.
struct Scratch {
    extrinsic: Vec<i16>,
    min1: Vec<u16>,
    min2: Vec<u16>,
    argmin: Vec<u16>,
    sign: Vec<u16>,
}

/// LLRs in fixed point, saturated at +-(2^15 - 1) so that every magnitude fits 15 bits.
fn quantise(llrs: &[f32]) -> Vec<i16> {
    llrs.iter()
        .map(|&l| (l * LLR_SCALE).round().clamp(-32767.0, 32767.0) as i16)
        .collect()
}

/// 0.75 a to the nearest unit (a - round(a / 4)): [`MIN_SUM_NORMALISATION`] without a
/// multiply that could overflow 16 bits (a <= 2^15, so a + 2 cannot).
#[inline(always)]
fn normalise(a: u16) -> u16 {
    a - ((a + 2) >> 2)
}

impl LayeredDecoder {
    /// Variables the LLR input must hold (68 Z or 52 Z).
    pub fn variable_count(&self) -> usize {
        self.variable_count
    }

    /// Check rows in use.
    pub fn row_count(&self) -> usize {
        self.layers.len() * self.z
    }

    /// Decodes the channel LLRs of every variable (0 for punctured and untransmitted ones),
    /// stopping as soon as the syndrome is zero, after `max_iterations`, or once
    /// [`STALL_ITERATIONS`] iterations brought no new lowest count of unsatisfied checks.
    pub fn decode(
        &self,
        channel_llrs: &[f32],
        max_iterations: usize,
    ) -> Result<DecodeOutcome, PhyError> {
        if channel_llrs.len() != self.variable_count {
            return Err(PhyError::Length {
                what: "decoder LLRs",
                expected: self.variable_count,
                got: channel_llrs.len(),
            });
        }
        if let Some(index) = channel_llrs.iter().position(|l| l.is_nan()) {
            return Err(PhyError::NotFinite {
                what: "decoder LLR",
                index,
            });
        }
        let mut posterior = quantise(channel_llrs);
        let (syndrome_ok, iterations) = self.run(&mut posterior, max_iterations);
        Ok(DecodeOutcome {
            bits: posterior.iter().map(|&l| u8::from(l < 0)).collect(),
            syndrome_ok,
            iterations,
        })
    }

    /// The iterations, on the best instruction set this CPU has.
    fn run(&self, posterior: &mut [i16], max_iterations: usize) -> (bool, usize) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU was just found to support AVX2, the only requirement of
            // `run_avx2`; its body is the portable one, compiled for AVX2.
            return unsafe { self.run_avx2(posterior, max_iterations) };
        }
        self.iterate(posterior, max_iterations)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn run_avx2(&self, posterior: &mut [i16], max_iterations: usize) -> (bool, usize) {
        self.iterate(posterior, max_iterations)
    }

    #[inline(always)]
    fn iterate(&self, posterior: &mut [i16], max_iterations: usize) -> (bool, usize) {
        let z = self.z;
        let blocks: usize = self.layers.iter().map(Vec::len).sum();
        let mut check_messages = vec![0i16; blocks * z];
        let mut s = Scratch {
            extrinsic: vec![0; self.max_row_weight * z],
            min1: vec![0; z],
            min2: vec![0; z],
            argmin: vec![0; z],
            sign: vec![0; z],
        };
        let mut iterations = 0;
        let mut unsatisfied = self.unsatisfied_checks(posterior, &mut s.sign);
        let (mut fewest, mut since_fewest) = (unsatisfied, 0);
        while unsatisfied > 0 && iterations < max_iterations && since_fewest < STALL_ITERATIONS {
            let mut offset = 0;
            for layer in &self.layers {
                let messages = &mut check_messages[offset * z..(offset + layer.len()) * z];
                offset += layer.len();
                update_layer(layer, z, posterior, messages, &mut s);
            }
            iterations += 1;
            unsatisfied = self.unsatisfied_checks(posterior, &mut s.sign);
            if unsatisfied < fewest {
                (fewest, since_fewest) = (unsatisfied, 0);
            } else {
                since_fewest += 1;
            }
        }
        (unsatisfied == 0, iterations)
    }

    /// Used check rows with an odd number of negative LLRs (`parity` is scratch).
    #[inline(always)]
    fn unsatisfied_checks(&self, llrs: &[i16], parity: &mut [u16]) -> usize {
        let z = self.z;
        self.layers
            .iter()
            .map(|layer| {
                parity.fill(0);
                for &(k, shift) in layer {
                    let column = &llrs[k * z..(k + 1) * z];
                    let (head, tail) = parity.split_at_mut(z - shift);
                    for (run, column_run) in [(head, &column[shift..]), (tail, &column[..shift])] {
                        for (p, &l) in run.iter_mut().zip(column_run) {
                            *p ^= (l as u16) >> 15;
                        }
                    }
                }
                parity.iter().map(|&p| usize::from(p)).sum::<usize>()
            })
            .sum()
    }
}

/// One layer: variable-to-check messages (each posterior without this layer's last
/// message), then check-to-variable (the sign of the others times their smallest
/// magnitude, normalised) and the new posteriors. Adds saturate at the i16 range.
#[inline(always)]
fn update_layer(
    layer: &[(usize, usize)],
    z: usize,
    posterior: &mut [i16],
    messages: &mut [i16],
    s: &mut Scratch,
) {
    s.min1.fill(MAGNITUDE_CAP);
    s.min2.fill(MAGNITUDE_CAP);
    s.argmin.fill(0);
    s.sign.fill(0);
    for (b, &(k, shift)) in layer.iter().enumerate() {
        let t = &mut s.extrinsic[b * z..(b + 1) * z];
        let m = &messages[b * z..(b + 1) * z];
        let column = &posterior[k * z..(k + 1) * z];
        let (t_head, t_tail) = t.split_at_mut(z - shift);
        let (m_head, m_tail) = m.split_at(z - shift);
        for (runs_t, runs_m, runs_p) in [
            (t_head, m_head, &column[shift..]),
            (t_tail, m_tail, &column[..shift]),
        ] {
            for ((tv, &mv), &pv) in runs_t.iter_mut().zip(runs_m).zip(runs_p) {
                *tv = pv.saturating_sub(mv);
            }
        }
        accumulate(
            t,
            b as u16,
            &mut s.min1,
            &mut s.min2,
            &mut s.argmin,
            &mut s.sign,
        );
    }
    for (b, &(k, shift)) in layer.iter().enumerate() {
        let t = &s.extrinsic[b * z..(b + 1) * z];
        let m = &mut messages[b * z..(b + 1) * z];
        check_to_variable(m, t, b as u16, &s.min1, &s.min2, &s.argmin, &s.sign);
        let column = &mut posterior[k * z..(k + 1) * z];
        let (column_head, column_tail) = column.split_at_mut(shift);
        let (t_head, t_tail) = t.split_at(z - shift);
        let (m_head, m_tail) = m.split_at(z - shift);
        for (runs_p, runs_t, runs_m) in
            [(column_tail, t_head, m_head), (column_head, t_tail, m_tail)]
        {
            for ((pv, &tv), &mv) in runs_p.iter_mut().zip(runs_t).zip(runs_m) {
                *pv = tv.saturating_add(mv);
            }
        }
    }
}

// The per-lane loops take their arrays as separate slice arguments and walk them with
// zipped iterators: the compiler then knows they do not overlap and are equally long, and
// vectorises them (fields of one struct reached through a `&mut` it cannot tell apart).

/// Folds block `b`'s variable-to-check messages `t` into the two smallest magnitudes, the
/// block holding the smallest, and the sign parity of each check row.
#[inline(always)]
fn accumulate(
    t: &[i16],
    b: u16,
    min1: &mut [u16],
    min2: &mut [u16],
    argmin: &mut [u16],
    sign: &mut [u16],
) {
    let mins = min1.iter_mut().zip(min2.iter_mut());
    let rest = argmin.iter_mut().zip(sign.iter_mut());
    for ((&tv, (m1, m2)), (am, sg)) in t.iter().zip(mins).zip(rest) {
        let (a, old1, old2, old_arg) = (tv.unsigned_abs(), *m1, *m2, *am);
        // Branch-free (min and max, one select) so that it vectorises.
        *m2 = old2.min(old1.max(a));
        *m1 = old1.min(a);
        *am = if a < old1 { b } else { old_arg };
        *sg ^= tv as u16;
    }
}

/// Block `b`'s check-to-variable messages: the others' sign parity times their smallest
/// magnitude, normalised.
#[inline(always)]
fn check_to_variable(
    messages: &mut [i16],
    t: &[i16],
    b: u16,
    min1: &[u16],
    min2: &[u16],
    argmin: &[u16],
    sign: &[u16],
) {
    let mins = min1.iter().zip(min2);
    let rest = argmin.iter().zip(sign);
    for (((mv, &tv), (&m1, &m2)), (&am, &sg)) in messages.iter_mut().zip(t).zip(mins).zip(rest) {
        let smallest_other = if am == b { m2 } else { m1 };
        // At most 0.75 * 2^15, so it fits an i16.
        let magnitude = normalise(smallest_other) as i16;
        let negative = ((sg ^ tv as u16) >> 15) != 0;
        *mv = if negative { -magnitude } else { magnitude };
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_bits(rng: &mut ChaCha8Rng, n: usize) -> Vec<u8> {
        (0..n).map(|_| rng.random_range(0..2u8)).collect()
    }

    /// H c over GF(2), computed from the toolbox's sparse H (not from our base rows).
    fn syndrome_weight(h: &SparseMatrix, word: &[u8]) -> usize {
        (0..h.num_rows())
            .filter(|&r| h.iter_row(r).fold(0u8, |acc, &c| acc ^ word[c]) == 1)
            .count()
    }

    #[test]
    fn base_graph_selection_follows_7_2_2() {
        assert_eq!(BaseGraph::select(292, 0.9), BaseGraph::Bg2);
        assert_eq!(BaseGraph::select(293, 0.9), BaseGraph::Bg1);
        assert_eq!(BaseGraph::select(3824, 0.67), BaseGraph::Bg2);
        assert_eq!(BaseGraph::select(3824, 0.68), BaseGraph::Bg1);
        assert_eq!(BaseGraph::select(3825, 0.5), BaseGraph::Bg1);
        assert_eq!(BaseGraph::select(8000, 0.25), BaseGraph::Bg2);
        // The paper's pairs: rate 2/3 = 0.667 <= 0.67 keeps base graph 2.
        assert_eq!(BaseGraph::select(3056, 2.0 / 3.0), BaseGraph::Bg2);
    }

    #[test]
    fn lifting_sizes_are_table_5_3_2_1() {
        let sizes = lifting_sizes();
        assert_eq!(sizes.len(), 51);
        assert_eq!(sizes[..8], [2, 3, 4, 5, 6, 7, 8, 9]);
        assert_eq!(*sizes.last().unwrap(), 384);
        for z in &sizes {
            // Z = a 2^j with a in {2, 3, 5, 7, 9, 11, 13, 15}.
            let odd = z >> z.trailing_zeros();
            assert!([1, 3, 5, 7, 9, 11, 13, 15].contains(&odd), "{z}");
        }
    }

    #[test]
    fn code_sizes_follow_5_2_2_for_the_frames_used() {
        // (B, Z, K, F) for base graph 2: K_b = 6, 8, 10 by B; smallest Z with K_b Z >= B.
        for (b, z, filler) in [
            (170, 30, 130),
            (341, 44, 99),
            (682, 72, 38),
            (1536, 160, 64),
            (3072, 320, 128),
        ] {
            let p = CodeParams::new(BaseGraph::Bg2, b).unwrap();
            assert_eq!(
                (p.z, p.k, p.n, p.filler()),
                (z, 10 * z, 50 * z, filler),
                "B = {b}"
            );
        }
        let p = CodeParams::new(BaseGraph::Bg1, 8448).unwrap();
        assert_eq!((p.z, p.k, p.n, p.filler()), (384, 8448, 66 * 384, 0));
        assert!(CodeParams::new(BaseGraph::Bg2, 3841).is_err());
        assert!(CodeParams::new(BaseGraph::Bg1, 0).is_err());
    }

    #[test]
    fn every_codeword_satisfies_h_c_for_both_graphs_and_the_lifting_sizes_used() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let cases = [
            (BaseGraph::Bg2, 170),
            (BaseGraph::Bg2, 341),
            (BaseGraph::Bg2, 682),
            (BaseGraph::Bg2, 1536),
            (BaseGraph::Bg2, 3072),
            (BaseGraph::Bg2, 100), // Z = 20 (set 2, where BG2's shifts differ most)
            (BaseGraph::Bg1, 300), // Z = 14
            (BaseGraph::Bg1, 4000),
            (BaseGraph::Bg1, 8448), // Z = 384
        ];
        for (bg, b) in cases {
            let params = CodeParams::new(bg, b).unwrap();
            let code = LdpcCode::new(params).unwrap();
            let h = params.parity_check().unwrap();
            for _ in 0..3 {
                let block = random_bits(&mut rng, b);
                let word = code.encode(&block).unwrap();
                assert_eq!(word.len(), params.full_len());
                assert_eq!(word[..b], block[..], "systematic");
                assert!(word[b..params.k].iter().all(|&x| x == 0), "filler");
                assert_eq!(syndrome_weight(&h, &word), 0, "{bg:?} Z = {}", params.z);
            }
            // A single flipped bit breaks the syndrome (the check itself can fail).
            let mut word = code.encode(&random_bits(&mut rng, b)).unwrap();
            word[params.k + 3] ^= 1;
            assert!(syndrome_weight(&h, &word) > 0);
        }
    }

    #[test]
    fn decoder_corrects_errors_and_reports_a_hopeless_word() {
        let params = CodeParams::new(BaseGraph::Bg2, 341).unwrap();
        let code = LdpcCode::new(params).unwrap();
        let decoder = code.decoder(code.base_row_count());
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let block = random_bits(&mut rng, 341);
        let word = code.encode(&block).unwrap();
        // BPSK-like LLRs of magnitude 2 with 3% of the signs flipped, first 2Z erased.
        let mut llrs: Vec<f32> = word
            .iter()
            .map(|&b| if b == 0 { 2.0 } else { -2.0 })
            .collect();
        for l in llrs.iter_mut().take(2 * params.z) {
            *l = 0.0;
        }
        for i in (2 * params.z..llrs.len()).step_by(33) {
            llrs[i] = -llrs[i];
        }
        let out = decoder.decode(&llrs, MAX_ITERATIONS).unwrap();
        assert!(out.syndrome_ok && out.iterations > 0);
        assert_eq!(out.bits, word);
        // Pure noise: no codeword within reach, the syndrome says so.
        let noise: Vec<f32> = (0..llrs.len())
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let out = decoder.decode(&noise, MAX_ITERATIONS).unwrap();
        assert!(!out.syndrome_ok);
        // It stalls and is given up before the cap, but not before the stall window.
        assert!(
            (STALL_ITERATIONS..MAX_ITERATIONS).contains(&out.iterations),
            "{} iterations",
            out.iterations
        );
        // The AVX2 build (when this CPU has it) and the portable one decode alike.
        let mut noisy = llrs.clone();
        for l in noisy.iter_mut().skip(2 * params.z).step_by(9) {
            *l = -*l;
        }
        for input in [&noisy, &noise] {
            let (mut portable, mut best) = (quantise(input), quantise(input));
            let portable_outcome = decoder.iterate(&mut portable, MAX_ITERATIONS);
            assert_eq!(decoder.run(&mut best, MAX_ITERATIONS), portable_outcome);
            assert_eq!(best, portable);
        }
        // Huge and infinite LLRs saturate instead of wrapping.
        assert_eq!(
            quantise(&[1e9, -1e9, f32::INFINITY, -0.04, 0.04]),
            [32767, -32767, 32767, -1, 1]
        );
        // Wrong length and NaN are errors.
        assert!(decoder.decode(&llrs[1..], 5).is_err());
        llrs[7] = f32::NAN;
        assert!(decoder.decode(&llrs, 5).is_err());
    }
}
