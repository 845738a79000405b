//! The MAPPO formation policy offline (paper Section 3.3): [`env`] vectorised in-process
//! episodes through the follower's own sensor model and observation builder, [`mappo`] the
//! learner, [`hover`] the auxiliary loss that makes a formed follower hold still, [`train`] the stages, teachers and distillation, [`eval`] a policy on fresh
//! episodes, [`bench`] training throughput and inference cost.

pub mod bench;
pub mod env;
pub mod eval;
pub mod hover;
pub mod mappo;
pub mod masia;
pub mod train;

use follower::observation::ObstacleSource;

/// The obstacle source's name in paths and on the command line (`semantic`: the broadcast,
/// SemanticBC-DecAF; `decaf`: local sensing only). Here, not in `train`, so that `eval`
/// does not reach into `train` while `train` calls `eval`.
pub fn source_name(s: ObstacleSource) -> &'static str {
    match s {
        ObstacleSource::Local => "decaf",
        ObstacleSource::Broadcast => "semantic",
    }
}

/// The source of a name given by [`source_name`] (CLI values).
pub fn source_from_name(name: &str) -> Option<ObstacleSource> {
    [ObstacleSource::Broadcast, ObstacleSource::Local]
        .into_iter()
        .find(|s| source_name(*s) == name)
}
