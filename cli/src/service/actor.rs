//! `maskrl actor`: joins a learner, acts with the policy it publishes, streams unrolls back.
//! A lost connection is a new incarnation: the actor joins again and starts a fresh stream
//! (the learner refuses the old incarnation's leftovers).

use std::sync::atomic::Ordering;
use std::time::Duration;

use ::actor::act::{ActorError, ActorReport, ActorSpec, Shard, run_counting};
use transport::grpc::client::LearnerLink;
use transport::shm::ShmUnrollSink;

use crate::service::{Connect, Template, interrupted, joined_config};

#[derive(clap::Args)]
pub struct ActorArgs {
    /// The learner's address (host:port).
    #[arg(long)]
    pub(crate) learner: String,
    #[command(flatten)]
    pub(crate) connect: Connect,
    /// A name for the learner's logs (default host:pid).
    #[arg(long)]
    pub(crate) name: Option<String>,
    /// How long to keep trying to reach the learner before giving up.
    #[arg(long, default_value_t = 60)]
    pub(crate) patience_s: u64,
    /// Stream unrolls over iceoryx2 shared memory (the learner runs on this host with
    /// `--shm`); joining and the policy still go over gRPC.
    #[arg(long)]
    pub(crate) shm: bool,
    /// PPO runs: which slice of the workers this actor steps (0 ≤ shard < the learner's
    /// `--ppo-shards`). Ignored by IMPALA learners.
    #[arg(long, default_value_t = 0)]
    pub(crate) shard: u32,
}

pub fn run(args: ActorArgs) -> anyhow::Result<()> {
    let stop = interrupted();
    let name = args
        .name
        .clone()
        .unwrap_or_else(|| format!("actor-{}", std::process::id()));
    let patience = Duration::from_secs(args.patience_s);
    let security = args.connect.security()?;
    let mut backoff = Duration::from_millis(200);
    // Over every incarnation: a learner that restarts (or closes a stream as it shuts
    // down) starts a new one, and the last may send nothing.
    let mut sent = ActorReport::default();
    let mut incarnations = 0u32;
    loop {
        let link = LearnerLink::connect(&args.learner, &security, patience)?;
        let join = link.join(&name, if args.shm { "shm" } else { "grpc" })?;
        let cfg = joined_config(&join.config_toml)?;
        let template = Template::new(&cfg)?;
        let spec = spec_of(&args, &join, &cfg)?;
        incarnations += 1;
        tracing::info!(
            actor_id = join.actor_id,
            incarnation = join.incarnation,
            run = join.run_id,
            "joined the learner"
        );
        let mut source = link.policy_source(template.decode);
        let acted = if args.shm {
            let mut sink = ShmUnrollSink::open(&join)?.with_shard(args.shard);
            let acted = run_counting(&spec, &mut source, &mut sink, &stop, &mut sent);
            if sink.undelivered() > 0 {
                tracing::warn!(
                    undelivered = sink.undelivered(),
                    "unrolls no shared-memory ingress took"
                );
            }
            acted.map(|()| None)
        } else {
            let mut sink = link.unroll_sink(&join).with_shard(args.shard);
            run_counting(&spec, &mut source, &mut sink, &stop, &mut sent).and_then(|()| {
                let summary = sink.finish().map_err(|source| ActorError::Link {
                    index: join.actor_id,
                    source,
                })?;
                Ok(Some(summary))
            })
        };
        match acted {
            Ok(summary) => {
                // `accepted`/`rejected`: the learner's count for the last stream only (a
                // lost stream's summary never arrives).
                tracing::info!(
                    unrolls = sent.unrolls,
                    frames = sent.frames,
                    incarnations,
                    accepted = summary.as_ref().map(|s| s.accepted),
                    rejected = summary.as_ref().map(|s| s.rejected),
                    "actor done"
                );
                return Ok(());
            }
            Err(ActorError::Link { source, .. }) if !stop.load(Ordering::Relaxed) => {
                tracing::warn!(
                    error = %source,
                    unrolls = sent.unrolls,
                    retry_in = ?backoff,
                    "lost the learner; joining again"
                );
                std::thread::sleep(backoff);
                backoff = (backoff * 2).min(Duration::from_secs(5));
            }
            Err(e) => return Err(e.into()),
        }
    }
}

/// Who this actor is in the run the learner described at `Join`.
fn spec_of(
    args: &ActorArgs,
    join: &proto::v1::JoinReply,
    cfg: &learner::config::RunConfig,
) -> anyhow::Result<ActorSpec> {
    let sync = match join.ppo_shards {
        0 => None,
        count if args.shard < count => Some(Shard {
            index: args.shard,
            count,
        }),
        count => anyhow::bail!(
            "--shard {}: the learner runs PPO with {count} shard(s), 0..{count}",
            args.shard
        ),
    };
    Ok(ActorSpec {
        curriculum: cfg.curriculum.clone(),
        envs_per_actor: join.envs_per_actor as usize,
        unroll_len: join.unroll_len as usize,
        seed: cfg.seed,
        index: join.actor_id,
        sync,
    })
}
