//! `maskrl learner`: the IMPALA learner as a gRPC service. Actors (`maskrl actor`) join it;
//! an evaluator process (`maskrl evaluator`) pulls its eval points when
//! `--external-evaluator` is given, otherwise a thread of the learner evaluates.

use std::net::SocketAddr;

use crate::run::{self, RunArgs};
use crate::run_impala::ServiceOpts;
use crate::service::ServeTls;

#[derive(clap::Args)]
pub struct LearnerArgs {
    #[command(flatten)]
    pub(crate) run: RunArgs,
    /// Address of the Learner service. The default binds loopback only; port 0 picks a free
    /// port. The bound address is written to RUN_DIR/learner.addr.
    #[arg(long, default_value = "127.0.0.1:50051")]
    pub(crate) listen: SocketAddr,
    /// Shared bearer token every RPC must carry (`authorization: Bearer <token>`).
    #[arg(long, env = "MASKRL_TOKEN", hide_env_values = true)]
    pub(crate) token: Option<String>,
    #[command(flatten)]
    pub(crate) tls: ServeTls,
    /// Leave evaluation to a `maskrl evaluator` process (the learner keeps each eval
    /// boundary's snapshot until the evaluator acknowledges it).
    #[arg(long)]
    pub(crate) external_evaluator: bool,
    /// Actor threads inside the learner process, beside the remote ones.
    #[arg(long, default_value_t = 0)]
    pub(crate) local_actors: usize,
    /// Drop unrolls acted with a policy more than this many learner steps old (counted).
    #[arg(long)]
    pub(crate) max_policy_lag: Option<u64>,
    /// Also take unrolls from same-host actors (`maskrl actor --shm`) over iceoryx2 shared
    /// memory; the service's name reaches them in their `JoinReply`.
    #[arg(long)]
    pub(crate) shm: bool,
    /// PPO configs: how many actors (`maskrl actor --shard 0..N`) split the config's
    /// `ppo.n_workers`; each iteration waits for one rollout from each. One shard gives
    /// `maskrl run`'s numbers exactly.
    #[arg(long, default_value_t = 1)]
    pub(crate) ppo_shards: usize,
}

pub fn run(args: LearnerArgs) -> anyhow::Result<()> {
    let opts = ServiceOpts {
        listen: args.listen,
        token: args.token,
        external_evaluator: args.external_evaluator,
        local_actors: args.local_actors,
        max_policy_lag: args.max_policy_lag,
        shm: args.shm,
        tls: args.tls.load()?,
        ppo_shards: args.ppo_shards,
    };
    run::execute(args.run, Some(&opts))
}
