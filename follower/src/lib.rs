//! The follower process: a low-altitude UAV that receives the leader's broadcast through its
//! own channel, finds the obstacles in the reconstructed image, fuses them with what it
//! senses locally and decides its acceleration.
//!
//! Layout:
//! - [`sensor`]: the sensor model, the only code that reads ground truth; obstacle fusion.
//! - [`channel`]: AWGN / Rayleigh block fading, one seeded channel per follower.
//! - [`codec`]: the semantic decoder network and its local loss.
//! - [`scheme`]: the receive side of each broadcast scheme (`raw`; `semantic` around
//!   [`codec`]'s decoder; `digital`, `digital-list` around [`digital`]).
//! - [`digital`]: the digital chain's receiver (QAM, LDPC, CRC through `phy`; BPG or WebP).
//! - [`bpg`]: BPG decoding (the container, the rebuilt VPS/SPS, libde265 with the cargo
//!   feature `bpg`).
//! - [`receive`]: what every receiver is and yields ([`receive::ReceiveScheme`]), shared by
//!   `scheme` and `digital` without either depending on the other's module.
//! - [`extract`]: connected components -> obstacle positions (the classical baseline).
//! - [`controller`]: the classical formation + obstacle-avoidance controller.
//! - [`observation`]: the formation policy's input vector.
//! - [`policy`]: the learned formation policy (MAPPO actor) and its weight files.
//! - [`masia`]: the MASIA (MAPPO port) baseline: peer messages, attention aggregator, actor.
//! - [`peers`]: a MASIA follower's peer-message link (publish own, read the others').
//! - [`route`]: the shortest way to the slot around the known obstacles (navigation input).
//! - [`safety`]: the safety layer every action passes before it is published.
//! - [`agent`]: the follower's loop over iceoryx2.
//!
//! Invariant: a follower never reads another follower's state except through the sensor
//! model's observation radius or, under MASIA, the messages the others chose to send; the
//! world's ground truth enters only through [`sensor`].

pub mod agent;
pub mod bpg;
pub mod channel;
pub mod codec;
pub mod controller;
pub mod delivery;
pub mod detector;
pub mod digital;
pub mod extract;
pub mod masia;
pub mod observation;
pub mod peers;
pub mod policy;
pub mod receive;
pub mod route;
pub mod safety;
pub mod scheme;
pub mod sensor;
pub mod timing;
