//! `swarm eval masia-timing`: MASIA (MAPPO port) with messages of the previous tick (one
//! pass per tick, the shipped policy) against messages of the same tick (a two-phase tick,
//! a policy trained for it), each flown with the timing it was trained on, on the same
//! seeds: ticks to formation per swarm size and ticks to re-form after each removal, with
//! the paired differences. What the second phase costs in time is the lockstep benchmark's
//! part (`swarm bench lockstep`, docs/experiments/formation.md).

use crate::formation::{
    parse_layouts, reform_or_censored, run_episode, Deciders, Episode, Method, Radio, SeedSet,
    REMOVAL_EVERY,
};
use crate::progress::Progress;
use crate::stats::mean_ci;
use anyhow::{Context, Result};
use follower::controller::ClassicalController;
use follower::masia::{MasiaPolicy, MessageTiming};
use ipc_types::SwarmConfig;
use rayon::prelude::*;
use std::path::{Path, PathBuf};

/// Options of `swarm eval masia-timing`.
#[derive(Debug, Clone, clap::Args)]
pub struct MasiaTimingArgs {
    /// The policy trained on messages of the previous tick.
    #[arg(long, default_value = "models/policy/masia/masia")]
    pub previous_tick_policy: PathBuf,
    /// The policy trained on messages of the same tick
    /// (`swarm train policy --method masia --masia-messages same-tick`).
    #[arg(long, default_value = "models/policy/masia-same-tick/masia")]
    pub same_tick_policy: PathBuf,
    /// Swarm sizes.
    #[arg(long, value_delimiter = ',', default_value = "3,4,5,6,7,8")]
    pub sizes: Vec<usize>,
    /// Episodes per size (paired seeds, Figure 13's).
    #[arg(long, default_value_t = 50)]
    pub episodes: usize,
    /// Starting sizes of the removal runs (Figure 14's: a follower removed every 80 ticks).
    #[arg(long, value_delimiter = ',', default_value = "8,6,4")]
    pub removal_sizes: Vec<usize>,
    /// Episodes per starting size (Figure 14's seeds).
    #[arg(long, default_value_t = 10)]
    pub removal_episodes: usize,
    /// Obstacle layouts.
    #[arg(long, value_delimiter = ',', default_value = "wall,scattered")]
    pub layouts: Vec<String>,
    /// Which seeds.
    #[arg(long = "seed-set", value_enum, default_value_t = SeedSet::Test)]
    pub seed_set: SeedSet,
    /// Output directory (`masia-timing.csv`, `masia-timing-reform.csv`).
    #[arg(long, default_value = "results/formation")]
    pub out: PathBuf,
    /// Worker threads (one episode each).
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
}

/// Runs both policies over every layout and writes the two tables.
pub fn run(cfg: &SwarmConfig, args: &MasiaTimingArgs) -> Result<()> {
    anyhow::ensure!(args.episodes > 0, "--episodes must be >= 1");
    for &n in args.sizes.iter().chain(&args.removal_sizes) {
        cfg.check_followers(n)?;
        anyhow::ensure!(
            (2..=follower::masia::MAX_SLOTS).contains(&n),
            "--sizes / --removal-sizes: {n} is outside 2..={} (MASIA's message slots)",
            follower::masia::MAX_SLOTS
        );
    }
    let load = |stem: &Path, want: MessageTiming| -> Result<MasiaPolicy> {
        let (p, _, _) = follower::masia::load(stem)
            .with_context(|| format!("the {} MASIA policy", want.name()))?;
        anyhow::ensure!(
            p.timing == want,
            "{}: trained on {} messages, not {}",
            stem.display(),
            p.timing.name(),
            want.name()
        );
        Ok(p)
    };
    let previous = load(&args.previous_tick_policy, MessageTiming::PreviousTick)?;
    let same = load(&args.same_tick_policy, MessageTiming::SameTick)?;
    let layouts = parse_layouts(&args.layouts)?;
    // Unused by MASIA episodes, but a Deciders holds them.
    let vm = candle_nn::VarMap::new();
    let formation = follower::policy::FormationPolicy::new(
        candle_nn::VarBuilder::from_varmap(&vm, candle_core::DType::F32, &candle_core::Device::Cpu),
        cfg.physics.max_accel,
    )?;
    let (d_prev, d_same) = [&previous, &same]
        .map(|p| Deciders {
            decaf: &formation,
            semantic: &formation,
            classical: ClassicalController::new(cfg),
            masia: Some(p),
        })
        .into();
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let mut form = csv::Writer::from_path(args.out.join("masia-timing.csv"))?;
    form.write_record([
        "layout",
        "n",
        "episodes",
        "previous_formed",
        "previous_mean_ticks",
        "previous_ci95",
        "same_formed",
        "same_mean_ticks",
        "same_ci95",
        "same_minus_previous",
        "ci95_diff",
        "agent_contacts",
        "obstacle_contacts",
        "min_separation",
    ])?;
    let mut reform = csv::Writer::from_path(args.out.join("masia-timing-reform.csv"))?;
    reform.write_record([
        "layout",
        "n0",
        "episodes",
        "removals",
        "previous_reformed",
        "previous_mean_ticks",
        "previous_ci95",
        "same_reformed",
        "same_mean_ticks",
        "same_ci95",
        "same_minus_previous",
        "ci95_diff",
        "agent_contacts",
        "obstacle_contacts",
    ])?;
    let cap = cfg.lockstep.max_ticks;
    let first = args.seed_set.formation_first();
    let progress =
        Progress::new((layouts.len() * (args.sizes.len() + args.removal_sizes.len())) as u64);
    println!("| layout | N | formed (t-1 / t) | ticks to formation, t-1 | same tick | same - previous (paired) |\n|---|---:|---:|---:|---:|---:|");
    for &layout in &layouts {
        let mut cfg = cfg.clone();
        cfg.scenario.layout = layout;
        let both = |n: usize, seed: u64, removal_every: u64| -> Result<[Episode; 2]> {
            let run = |d: &Deciders| -> Result<Episode> {
                let method = Method::Masia(Radio::IDEAL);
                Ok(run_episode(&cfg, d, method, n, seed, cap, removal_every, 0.0, 0)?.0)
            };
            Ok([run(&d_prev)?, run(&d_same)?])
        };
        for &n in &args.sizes {
            let eps: Vec<[Episode; 2]> = (0..args.episodes)
                .into_par_iter()
                .map(|k| both(n, first + k as u64, 0))
                .collect::<Result<_>>()?;
            let steps = |i: usize| -> Vec<f64> {
                eps.iter()
                    .filter_map(|e| e[i].formed_at)
                    .map(|t| t as f64)
                    .collect()
            };
            let (p, s) = (steps(0), steps(1));
            let ((pm, pci), (sm, sci)) = (mean_ci(&p), mean_ci(&s));
            // Paired by seed; an episode that did not form counts the cap.
            let diffs: Vec<f64> = eps
                .iter()
                .map(|e| {
                    e[1].formed_at.unwrap_or(cap) as f64 - e[0].formed_at.unwrap_or(cap) as f64
                })
                .collect();
            let (dm, dci) = mean_ci(&diffs);
            let (contacts, min_sep) = contacts_of(eps.iter().flatten());
            form.write_record([
                layout.name().to_string(),
                n.to_string(),
                args.episodes.to_string(),
                p.len().to_string(),
                format!("{pm:.1}"),
                format!("{pci:.1}"),
                s.len().to_string(),
                format!("{sm:.1}"),
                format!("{sci:.1}"),
                format!("{dm:.2}"),
                format!("{dci:.2}"),
                contacts.0.to_string(),
                contacts.1.to_string(),
                format!("{min_sep:.4}"),
            ])?;
            println!(
                "| {} | {n} | {} / {} | {pm:.1} ± {pci:.1} | {sm:.1} ± {sci:.1} | {dm:+.2} ± {dci:.2} |",
                layout.name(),
                p.len(),
                s.len()
            );
            progress.tick(&format!("{} N={n}: formation", layout.name()));
        }
        for &n0 in &args.removal_sizes {
            // Figure 14's seeds and interval: the removal sequence of a seed is the same
            // under both timings, so the re-form ticks pair removal by removal.
            let eps: Vec<[Episode; 2]> = (0..args.removal_episodes)
                .into_par_iter()
                .map(|k| both(n0, first + 10_000 + k as u64, REMOVAL_EVERY))
                .collect::<Result<_>>()?;
            let mut per = [Vec::new(), Vec::new()];
            let mut diffs = Vec::new();
            for e in &eps {
                let removals = e[0].reform_ticks.len().min(e[1].reform_ticks.len());
                for k in 0..removals {
                    let [a, b] = [0, 1].map(|i| reform_or_censored(&e[i], k, REMOVAL_EVERY));
                    if let (Some(a), Some(b)) = (a, b) {
                        diffs.push(b - a);
                    }
                }
                for (i, p) in per.iter_mut().enumerate() {
                    p.extend(e[i].reform_ticks.iter().flatten().map(|t| *t as f64));
                }
            }
            let removals: usize = eps.iter().map(|e| e[0].reform_ticks.len()).sum();
            let ((pm, pci), (sm, sci), (dm, dci)) =
                (mean_ci(&per[0]), mean_ci(&per[1]), mean_ci(&diffs));
            let (contacts, _) = contacts_of(eps.iter().flatten());
            reform.write_record([
                layout.name().to_string(),
                n0.to_string(),
                args.removal_episodes.to_string(),
                removals.to_string(),
                per[0].len().to_string(),
                format!("{pm:.2}"),
                format!("{pci:.2}"),
                per[1].len().to_string(),
                format!("{sm:.2}"),
                format!("{sci:.2}"),
                format!("{dm:.2}"),
                format!("{dci:.2}"),
                contacts.0.to_string(),
                contacts.1.to_string(),
            ])?;
            progress.tick(&format!(
                "{} N0={n0}: re-form after removals, t-1 {pm:.2}, same tick {sm:.2} ({dm:+.2} ± {dci:.2})",
                layout.name()
            ));
        }
    }
    form.flush()?;
    reform.flush()?;
    println!(
        "files: {}, {}",
        args.out.join("masia-timing.csv").display(),
        args.out.join("masia-timing-reform.csv").display()
    );
    Ok(())
}

/// Contacts of both kinds summed, and the smallest separation, over `eps`.
fn contacts_of<'a>(eps: impl Iterator<Item = &'a Episode>) -> ((u64, u64), f64) {
    eps.fold(((0, 0), f64::INFINITY), |((a, o), m), e| {
        (
            (a + e.agent_contacts, o + e.obstacle_contacts),
            m.min(e.min_separation),
        )
    })
}
