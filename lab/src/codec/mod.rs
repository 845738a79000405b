//! The semantic broadcast codec offline (paper Section 3.1): [`train`] the PPO codec and
//! the w/t MSE baseline, [`eval`] the transmission figures, [`bench`] the per-frame cost;
//! and the digital baseline's physical layer, [`phy_curves`] (BER / BLER vs SNR).

pub mod bench;

use anyhow::Result;
use ipc_types::config::DigitalSource;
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
    /// For the image: its source coder.
    pub source: DigitalSource,
}

impl DigitalConfig {
    /// Its name in CSVs: `digital-<pair>-<budget>` for WebP (the names before BPG came),
    /// `digital-bpg-<pair>-<budget>` for BPG, `digital-list-<pair>-<budget>`.
    pub fn name(&self) -> String {
        let slug = self
            .pair
            .label()
            .replace("-QAM ", "qam-")
            .replace('/', "of");
        let coder = match (self.id, self.source) {
            (SchemeId::Digital, DigitalSource::Bpg) => "-bpg",
            _ => "",
        };
        format!("{}{coder}-{slug}-{}", self.id.name(), self.budget.name())
    }

    /// What it is called in figures: the source coder (or the list) and the chain.
    pub fn what(&self) -> &'static str {
        match self.id {
            SchemeId::DigitalList => "obstacle list",
            _ => self.source.label(),
        }
    }
}

/// The source coders this build has: WebP, and BPG with the cargo feature `bpg` (said once
/// on stderr when it is left out, so a table without BPG rows says why).
pub fn digital_sources() -> Vec<DigitalSource> {
    if leader::bpg::AVAILABLE {
        vec![DigitalSource::Webp, DigitalSource::Bpg]
    } else {
        static SAID: std::sync::Once = std::sync::Once::new();
        SAID.call_once(|| {
            eprintln!("note: BPG rows left out: this build has no BPG coder (cargo feature `bpg`)")
        });
        vec![DigitalSource::Webp]
    }
}

/// Every source coder ([`digital_sources`]) with every (modulation, rate) pair in both
/// budgets (the semantic scheme's 256 channel uses; one 4608-bit codeword), then the
/// obstacle list of `broadcast.digital`.
pub fn digital_configs(cfg: &SwarmConfig) -> Result<Vec<DigitalConfig>> {
    let mut out = Vec::new();
    for source in digital_sources() {
        for budget in [Budget::EQUAL_BANDWIDTH, Budget::PaperCodewords(1)] {
            for pair in Pair::ALL {
                out.push(DigitalConfig {
                    id: SchemeId::Digital,
                    pair,
                    budget,
                    list_radius_px: None,
                    source,
                });
            }
        }
    }
    let d = &cfg.broadcast.digital;
    let mpp = 2.0 * cfg.arena.half_size / ipc_types::IMAGE_SIDE as f64;
    out.push(DigitalConfig {
        id: SchemeId::DigitalList,
        pair: Pair::from_config(d.list_qam, &d.list_rate)?,
        budget: Budget::ChannelUses(d.list_channel_uses as usize),
        list_radius_px: Some(cfg.scenario.obstacle_radius / mpp),
        source: DigitalSource::Webp,
    });
    Ok(out)
}
pub mod eval;
pub mod phy_curves;
pub mod train;
