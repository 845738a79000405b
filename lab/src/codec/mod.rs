//! The semantic broadcast codec offline (paper Section 3.1): [`train`] the PPO codec and
//! the w/t MSE baseline, [`eval`] the transmission figures, [`bench`] the per-frame cost;
//! and the digital baseline's physical layer, [`phy_curves`] (BER / BLER vs SNR).

pub mod bench;

use anyhow::Result;
use ipc_types::{SchemeId, SwarmConfig};
use phy::{Budget, Pair};

/// One digital configuration of the lab's sweeps and benchmark.
#[derive(Debug, Clone, Copy)]
pub struct DigitalConfig {
    /// `digital` or `digital-list`.
    pub id: SchemeId,
    /// The chain's (modulation, rate).
    pub pair: Pair,
    /// Its budget.
    pub budget: Budget,
    /// For the list: the obstacles' radius in pixels.
    pub list_radius_px: Option<f64>,
}

/// Every (modulation, rate) pair in both budgets (the semantic scheme's 256 channel uses;
/// one 4608-bit codeword), then the obstacle list of `broadcast.digital`.
pub fn digital_configs(cfg: &SwarmConfig) -> Result<Vec<DigitalConfig>> {
    let mut out = Vec::new();
    for budget in [Budget::EQUAL_BANDWIDTH, Budget::PaperCodewords(1)] {
        for pair in Pair::ALL {
            out.push(DigitalConfig {
                id: SchemeId::Digital,
                pair,
                budget,
                list_radius_px: None,
            });
        }
    }
    let d = &cfg.broadcast.digital;
    let mpp = 2.0 * cfg.arena.half_size / ipc_types::IMAGE_SIDE as f64;
    out.push(DigitalConfig {
        id: SchemeId::DigitalList,
        pair: Pair::from_config(d.list_qam, &d.list_rate)?,
        budget: Budget::ChannelUses(d.list_channel_uses as usize),
        list_radius_px: Some(cfg.scenario.obstacle_radius / mpp),
    });
    Ok(out)
}
pub mod eval;
pub mod phy_curves;
pub mod train;
