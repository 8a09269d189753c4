//! One actor against a learner address: joins, acts with the policy the learner publishes,
//! streams unrolls back until the run is finished. `maskrl actor` without reconnects,
//! shared memory or TLS.
//!
//! Usage: `remote_actor HOST:PORT [SHARD]` (a learner started with
//! `maskrl learner CONFIG --listen HOST:PORT`).

use std::error::Error;
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use actor::act::{ActorSpec, Shard};
use learner::config::RunConfig;
use learner::lifelong::{build_trainer, curriculum_shape};
use nn::wire::PolicyWeights;
use transport::grpc::client::{DecodePolicy, LearnerLink};
use transport::grpc::security::ClientSecurity;

fn main() -> Result<(), Box<dyn Error>> {
    let mut args = std::env::args().skip(1);
    let addr = args.next().ok_or("usage: remote_actor HOST:PORT [SHARD]")?;
    let shard: u32 = args.next().map_or(Ok(0), |s| s.parse())?;

    let link = LearnerLink::connect(&addr, &ClientSecurity::default(), Duration::from_secs(30))?;
    let join = link.join("remote-actor-example", "grpc")?;
    let cfg = RunConfig::from_toml(&join.config_toml)?;
    // Published weights are decoded on a network built from the learner's own config.
    let shape = curriculum_shape(&cfg)?;
    let n_tasks = shape.n_tasks;
    let template = Mutex::new(build_trainer(&cfg, &shape)?);
    let decode: DecodePolicy = Box::new(move |bytes: &[u8]| {
        let weights = PolicyWeights::from_bytes(bytes).map_err(|e| e.to_string())?;
        let net = template.lock().map_err(|e| e.to_string())?;
        net.snapshot_from(weights, n_tasks)
            .map_err(|e| e.to_string())
    });
    let spec = ActorSpec {
        curriculum: cfg.curriculum.clone(),
        envs_per_actor: join.envs_per_actor as usize,
        unroll_len: join.unroll_len as usize,
        seed: cfg.seed,
        index: join.actor_id,
        sync: (join.ppo_shards > 0).then_some(Shard {
            index: shard,
            count: join.ppo_shards,
        }),
    };
    let mut source = link.policy_source(decode);
    let mut sink = link.unroll_sink(&join).with_shard(shard);
    let stop = Arc::new(AtomicBool::new(false));
    let report = actor::act::run(&spec, &mut source, &mut sink, &stop)?;
    let summary = sink.finish()?;
    println!(
        "sent {} unrolls ({} frames); the learner accepted {}",
        report.unrolls, report.frames, summary.accepted
    );
    Ok(())
}
