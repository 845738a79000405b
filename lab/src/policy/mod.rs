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
