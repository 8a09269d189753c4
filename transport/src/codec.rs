//! [`crate::Unroll`] ⇄ `maskrl.v1.Unroll`: little-endian byte blocks, and the checks that
//! keep a malformed unroll out of the learner.

use bytes::Bytes;

use crate::Unroll;
use proto::v1;

use crate::TransportError;

/// Who sent an unroll and where it sits in its stream.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Origin {
    pub actor_id: u64,
    pub incarnation: u64,
    pub seq: u64,
    /// The curriculum position (task visit) the unroll was collected in.
    pub position: u32,
    /// The PPO shard that collected it (0 for IMPALA).
    pub shard: u32,
}

/// An actor's identity on the wire, from its `JoinReply`: stamps each of its unrolls with
/// the next sequence number.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Stamp {
    actor_id: u64,
    incarnation: u64,
    next_seq: u64,
    shard: u32,
}

impl Stamp {
    pub fn new(join: &v1::JoinReply) -> Self {
        Self {
            actor_id: join.actor_id,
            incarnation: join.incarnation,
            next_seq: 0,
            shard: 0,
        }
    }

    /// Tags every unroll with PPO shard `shard`.
    pub fn with_shard(self, shard: u32) -> Self {
        Self { shard, ..self }
    }

    /// The origin of the next unroll, collected in curriculum `position`.
    pub fn next(&mut self, position: u32) -> Origin {
        let origin = Origin {
            actor_id: self.actor_id,
            incarnation: self.incarnation,
            seq: self.next_seq,
            position,
            shard: self.shard,
        };
        self.next_seq += 1;
        origin
    }
}

/// What the learner accepts: the run's shapes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct UnrollShape {
    pub unroll_len: usize,
    pub n_envs: usize,
    pub obs_len: usize,
    pub n_tasks: usize,
    /// Discrete actions `0..n_actions` (when `action_dim` is 0).
    pub n_actions: usize,
    /// 0: discrete actions; D > 0: continuous actions of D values.
    pub action_dim: usize,
}

/// The wire form of `unroll`. Its float blocks become the message's bytes without a copy (on
/// little-endian machines): an actor has no use for an unroll once it is sent.
pub fn encode(unroll: Unroll, origin: Origin) -> v1::Unroll {
    let obs_bytes = as_bytes(&unroll.obs);
    v1::Unroll {
        actor_id: origin.actor_id,
        incarnation: origin.incarnation,
        seq: origin.seq,
        task: unroll.task as u32,
        position: origin.position,
        shard: origin.shard,
        policy_version: unroll.policy_version,
        unroll_len: unroll.unroll_len as u32,
        n_envs: unroll.n_envs as u32,
        obs_len: unroll.obs_len as u32,
        obs_encoding: u32::from(obs_bytes.is_some()),
        obs: match obs_bytes {
            Some(bytes) => bytes.into(),
            None => f32_bytes(unroll.obs),
        },
        actions: u32_bytes(unroll.actions.iter().map(|&a| a as u32)),
        action_dim: unroll.action_dim as u32,
        continuous_actions: f32_bytes(unroll.continuous_actions),
        normaliser: unroll
            .normaliser
            .map(|n| n.to_json().into())
            .unwrap_or_default(),
        log_probs: f32_bytes(unroll.log_probs),
        values: f32_bytes(unroll.values),
        rewards: f32_bytes(unroll.rewards),
        dones: unroll
            .dones
            .iter()
            .map(|&d| u8::from(d))
            .collect::<Vec<_>>()
            .into(),
        episode_returns: f32_bytes(unroll.episode_returns),
        episode_envs: u32_bytes(unroll.episode_envs.iter().map(|&e| e as u32)),
        logits: f32_bytes(unroll.logits),
        lead_logits: f32_bytes(unroll.lead_logits),
        lead_values: f32_bytes(unroll.lead_values),
    }
}

/// Decodes and validates an unroll against the run's shapes. Every failure names the field.
pub fn decode(msg: &v1::Unroll, shape: &UnrollShape) -> Result<(Unroll, Origin), TransportError> {
    let check = |field: &'static str, got: usize, want: usize| {
        if got == want {
            Ok(())
        } else {
            Err(TransportError::invalid(
                field,
                got,
                format!("the run uses {want}"),
            ))
        }
    };
    let (t, n, d) = (shape.unroll_len, shape.n_envs, shape.obs_len);
    check("unroll_len", msg.unroll_len as usize, t)?;
    check("n_envs", msg.n_envs as usize, n)?;
    check("obs_len", msg.obs_len as usize, d)?;
    if msg.task as usize >= shape.n_tasks {
        return Err(TransportError::invalid(
            "task",
            msg.task,
            format!("the curriculum has tasks 0..{}", shape.n_tasks),
        ));
    }
    let obs = match msg.obs_encoding {
        0 => f32s("obs", &msg.obs, (t + 1) * n * d)?,
        1 => {
            check("obs (bytes)", msg.obs.len(), (t + 1) * n * d)?;
            msg.obs.iter().map(|&b| f32::from(b)).collect()
        }
        other => {
            return Err(TransportError::invalid(
                "obs_encoding",
                other,
                "0 (f32) or 1 (u8)",
            ));
        }
    };
    check("action_dim", msg.action_dim as usize, shape.action_dim)?;
    let discrete_steps = if shape.action_dim == 0 { t * n } else { 0 };
    let actions: Vec<usize> = u32s("actions", &msg.actions, discrete_steps)?
        .into_iter()
        .map(|a| a as usize)
        .collect();
    let continuous_actions = f32s(
        "continuous_actions",
        &msg.continuous_actions,
        t * n * shape.action_dim,
    )?;
    let normaliser = if msg.normaliser.is_empty() {
        None
    } else {
        let n = nn::Normaliser::from_json(&msg.normaliser)
            .map_err(|e| TransportError::invalid("normaliser", "<json>", e.to_string()))?;
        if n.obs.width() > d {
            return Err(TransportError::invalid(
                "normaliser",
                n.obs.width(),
                format!("normalises more features than the {d} of an observation"),
            ));
        }
        Some(n)
    };
    if let Some(&bad) = actions.iter().find(|&&a| a >= shape.n_actions) {
        return Err(TransportError::invalid(
            "actions",
            bad,
            format!("the action space has {} actions", shape.n_actions),
        ));
    }
    let log_probs = f32s("log_probs", &msg.log_probs, t * n)?;
    let values = f32s("values", &msg.values, (t + 1) * n)?;
    let rewards = f32s("rewards", &msg.rewards, t * n)?;
    check("dones (bytes)", msg.dones.len(), t * n)?;
    if let Some(&bad) = msg.dones.iter().find(|&&b| b > 1) {
        return Err(TransportError::invalid(
            "dones",
            bad,
            "a done flag is 0 or 1",
        ));
    }
    let dones = msg.dones.iter().map(|&b| b == 1).collect();
    let episode_returns = f32s_any("episode_returns", &msg.episode_returns)?;
    let episode_envs: Vec<usize> = u32s_any("episode_envs", &msg.episode_envs)?
        .into_iter()
        .map(|e| e as usize)
        .collect();
    check(
        "episode_envs (count)",
        episode_envs.len(),
        episode_returns.len(),
    )?;
    if let Some(&bad) = episode_envs.iter().find(|&&e| e >= n) {
        return Err(TransportError::invalid(
            "episode_envs",
            bad,
            format!("the unroll has envs 0..{n}"),
        ));
    }
    // Behaviour logits come whole or not at all.
    let a = if msg.logits.is_empty() && msg.lead_logits.is_empty() && msg.lead_values.is_empty() {
        0
    } else {
        shape.n_actions
    };
    let logits = f32s("logits", &msg.logits, t * n * a)?;
    let lead_logits = f32s("lead_logits", &msg.lead_logits, n * a)?;
    let lead_values = f32s("lead_values", &msg.lead_values, if a > 0 { n } else { 0 })?;
    // Frames sent as bytes are finite by construction.
    let float_obs = (msg.obs_encoding == 0).then_some(("obs", &obs));
    for (field, xs) in float_obs.into_iter().chain([
        ("log_probs", &log_probs),
        ("values", &values),
        ("rewards", &rewards),
        ("continuous_actions", &continuous_actions),
        ("logits", &logits),
        ("lead_logits", &lead_logits),
        ("lead_values", &lead_values),
    ]) {
        if !all_finite(xs) {
            let bad = xs
                .iter()
                .find(|x| !x.is_finite())
                .expect("a value is not finite");
            return Err(TransportError::invalid(field, bad, "values must be finite"));
        }
    }
    let unroll = Unroll {
        task: msg.task as usize,
        policy_version: msg.policy_version,
        unroll_len: t,
        n_envs: n,
        obs_len: d,
        obs,
        actions,
        action_dim: shape.action_dim,
        continuous_actions,
        normaliser,
        log_probs,
        values,
        rewards,
        dones,
        episode_returns,
        episode_envs,
        logits,
        lead_logits,
        lead_values,
    };
    let origin = Origin {
        actor_id: msg.actor_id,
        incarnation: msg.incarnation,
        seq: msg.seq,
        position: msg.position,
        shard: msg.shard,
    };
    Ok((unroll, origin))
}

/// Values per branch-free block of the frame checks: small enough that a bad value stops the
/// work soon, large enough that the loop inside vectorises.
const BLOCK: usize = 1024;

/// `xs` as bytes, where one byte each carries every value bit for bit (integers 0..=255,
/// not -0.0: ProcGen's frames), else None.
fn as_bytes(xs: &[f32]) -> Option<Vec<u8>> {
    let mut out = Vec::with_capacity(xs.len());
    extend_as_bytes(&mut out, xs).then_some(out)
}

/// Appends `xs` to `out` as bytes where one byte each carries every value bit for bit
/// (integers 0..=255, not -0.0); false (and `out` holding part of them) where one does not.
/// The check rides along the conversion, branch-free within a block so that both
/// vectorise: a short-circuiting check took twice as long as the conversion.
pub fn extend_as_bytes(out: &mut Vec<u8>, xs: &[f32]) -> bool {
    const TWO_POW_23: f32 = 8_388_608.0;
    let start = out.len();
    out.resize(start + xs.len(), 0);
    for (o, x) in out[start..].chunks_mut(BLOCK).zip(xs.chunks(BLOCK)) {
        let mut exact = true;
        for (o, &x) in o.iter_mut().zip(x) {
            // Adding 2^23 puts an integer 0..=255 in the low mantissa byte of a float
            // whose other bits are 2^23's; subtracting it back must give `x` bit for bit.
            // Only float adds and integer compares: they vectorise, where a float-to-int
            // cast (saturating, NaN to 0) is a branchy scalar loop.
            let y = x + TWO_POW_23;
            let bits = y.to_bits();
            exact &=
                bits >> 8 == TWO_POW_23.to_bits() >> 8 && (y - TWO_POW_23).to_bits() == x.to_bits();
            *o = bits as u8;
        }
        if !exact {
            return false;
        }
    }
    true
}

/// Whether every value of `xs` is finite; branch-free within a block, so that it
/// vectorises (a short-circuiting search over a ProcGen unroll's 2M floats did not).
fn all_finite(xs: &[f32]) -> bool {
    const EXPONENT: u32 = 0x7f80_0000;
    xs.chunks(BLOCK).all(|block| {
        block
            .iter()
            .fold(true, |ok, x| ok & (x.to_bits() & EXPONENT != EXPONENT))
    })
}

/// f32 little-endian bytes of `xs`, which the caller is done with. On a little-endian
/// machine those are the floats' own memory, so the vector itself becomes the bytes' storage,
/// without a copy: the per-float loop that the other machines keep did not vectorise here (a
/// store and a capacity check per float) and took a quarter of a CT-graph unroll's delivery.
pub fn f32_bytes(xs: Vec<f32>) -> Bytes {
    if cfg!(target_endian = "little") {
        Bytes::from_owner(LeWords(xs))
    } else {
        xs.iter()
            .flat_map(|x| x.to_le_bytes())
            .collect::<Vec<u8>>()
            .into()
    }
}

/// Floats seen as their bytes (little-endian on the machines that wrap them).
struct LeWords(Vec<f32>);

impl AsRef<[u8]> for LeWords {
    fn as_ref(&self) -> &[u8] {
        bytemuck::cast_slice(&self.0)
    }
}

fn u32_bytes(xs: impl ExactSizeIterator<Item = u32>) -> Bytes {
    let mut out = Vec::with_capacity(xs.len() * 4);
    for x in xs {
        out.extend_from_slice(&x.to_le_bytes());
    }
    out.into()
}

fn f32s(field: &'static str, bytes: &[u8], n: usize) -> Result<Vec<f32>, TransportError> {
    if bytes.len() != n * 4 {
        return Err(TransportError::invalid(
            field,
            format!("{} bytes", bytes.len()),
            format!("the run's shapes need {n} f32 = {} bytes", n * 4),
        ));
    }
    f32s_any(field, bytes)
}

fn f32s_any(field: &'static str, bytes: &[u8]) -> Result<Vec<f32>, TransportError> {
    words(field, bytes, f32::from_le_bytes)
}

fn u32s(field: &'static str, bytes: &[u8], n: usize) -> Result<Vec<u32>, TransportError> {
    if bytes.len() != n * 4 {
        return Err(TransportError::invalid(
            field,
            format!("{} bytes", bytes.len()),
            format!("the run's shapes need {n} u32 = {} bytes", n * 4),
        ));
    }
    u32s_any(field, bytes)
}

fn u32s_any(field: &'static str, bytes: &[u8]) -> Result<Vec<u32>, TransportError> {
    words(field, bytes, u32::from_le_bytes)
}

/// Little-endian bytes as 4-byte words (a copy into aligned memory: the message's bytes
/// need not be aligned).
fn words<T: bytemuck::Pod>(
    field: &'static str,
    bytes: &[u8],
    from_le_bytes: fn([u8; 4]) -> T,
) -> Result<Vec<T>, TransportError> {
    if !bytes.len().is_multiple_of(4) {
        return Err(TransportError::invalid(
            field,
            format!("{} bytes", bytes.len()),
            "a whole number of 4-byte words",
        ));
    }
    Ok(if cfg!(target_endian = "little") {
        let mut out = vec![T::zeroed(); bytes.len() / 4];
        bytemuck::cast_slice_mut::<T, u8>(&mut out).copy_from_slice(bytes);
        out
    } else {
        bytes
            .chunks_exact(4)
            .map(|c| from_le_bytes(c.try_into().expect("4-byte chunk")))
            .collect()
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::strategy::Strategy;

    fn shape() -> UnrollShape {
        UnrollShape {
            unroll_len: 2,
            n_envs: 3,
            obs_len: 4,
            n_tasks: 8,
            n_actions: 3,
            action_dim: 0,
        }
    }

    fn unroll() -> Unroll {
        let (t, n, d) = (2, 3, 4);
        Unroll {
            task: 5,
            policy_version: 17,
            unroll_len: t,
            n_envs: n,
            obs_len: d,
            obs: (0..(t + 1) * n * d).map(|i| i as f32 * 0.5).collect(),
            actions: vec![0, 1, 2, 2, 1, 0],
            action_dim: 0,
            continuous_actions: Vec::new(),
            normaliser: None,
            log_probs: vec![-0.1, -0.2, -0.3, -0.4, -0.5, -0.6],
            values: (0..(t + 1) * n).map(|i| i as f32).collect(),
            rewards: vec![0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            dones: vec![false, true, false, false, false, true],
            episode_returns: vec![1.0, 1.0],
            episode_envs: vec![1, 2],
            logits: Vec::new(),
            lead_logits: Vec::new(),
            lead_values: Vec::new(),
        }
    }

    const ORIGIN: Origin = Origin {
        actor_id: 3,
        incarnation: 9,
        seq: 41,
        position: 5,
        shard: 2,
    };

    #[test]
    fn words_travel_little_endian() {
        let xs = [1.0f32, -2.5, f32::MIN_POSITIVE, 3.0e38];
        let want: Vec<u8> = xs.iter().flat_map(|x| x.to_le_bytes()).collect();
        assert_eq!(f32_bytes(xs.to_vec()).as_ref(), want.as_slice());
        // An odd offset: message bytes need not be aligned for f32.
        let mut shifted = vec![0xAB];
        shifted.extend_from_slice(&want);
        let back = f32s("values", &shifted[1..], xs.len()).unwrap();
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&back), bits(&xs));
        let us = [0u32, 1, 0xDEAD_BEEF];
        let ub = u32_bytes(us.into_iter());
        assert_eq!(
            ub.as_ref(),
            [0, 0, 0, 0, 1, 0, 0, 0, 0xEF, 0xBE, 0xAD, 0xDE]
        );
        assert_eq!(u32s("actions", &ub, 3).unwrap(), us);
        assert!(f32s_any("values", &want[..5]).is_err());
    }

    #[test]
    fn round_trip_is_exact() {
        let u = unroll();
        let (back, origin) = decode(&encode(u.clone(), ORIGIN), &shape()).unwrap();
        assert_eq!(back, u);
        assert_eq!(origin, ORIGIN);
    }

    #[test]
    fn behaviour_logits_round_trip_whole_or_not_at_all() {
        let mut u = unroll();
        u.logits = (0..2 * 3 * 3).map(|i| i as f32 * 0.25 - 1.0).collect();
        u.lead_logits = vec![0.5; 3 * 3];
        u.lead_values = vec![-1.0, 0.0, 1.0];
        u.validate().unwrap();
        let msg = encode(u.clone(), ORIGIN);
        assert_eq!(decode(&msg, &shape()).unwrap().0, u);
        let mut partial = msg.clone();
        partial.lead_values = Default::default();
        let err = decode(&partial, &shape()).unwrap_err().to_string();
        assert!(err.contains("lead_values"), "{err}");
        let mut short = msg;
        short.logits = short.logits.slice(4..);
        let err = decode(&short, &shape()).unwrap_err().to_string();
        assert!(err.contains("logits"), "{err}");
    }

    #[test]
    fn integer_frames_travel_as_bytes_and_come_back_exact() {
        let mut u = unroll();
        u.obs = (0..u.obs.len()).map(|i| (i * 37 % 256) as f32).collect();
        let msg = encode(u.clone(), ORIGIN);
        assert_eq!((msg.obs_encoding, msg.obs.len()), (1, u.obs.len()));
        assert_eq!(decode(&msg, &shape()).unwrap().0, u);
        // One value that a byte cannot hold keeps the whole block in f32.
        u.obs[3] = -0.0;
        let msg = encode(u.clone(), ORIGIN);
        assert_eq!((msg.obs_encoding, msg.obs.len()), (0, 4 * u.obs.len()));
        assert_eq!(decode(&msg, &shape()).unwrap().0, u);
    }

    #[test]
    fn bytes_hold_integers_0_to_255_only_in_every_block() {
        let frames: Vec<f32> = (0..3000).map(|i| (i % 256) as f32).collect();
        assert_eq!(
            as_bytes(&frames).unwrap(),
            (0..3000).map(|i| (i % 256) as u8).collect::<Vec<_>>()
        );
        let bad_values = [
            256.0,
            0.5,
            255.5,
            -1.0,
            -256.0,
            -0.0,
            1e-45,
            8_388_608.0,
            8_388_863.0,
            1e9,
            f32::NAN,
            f32::from_bits(0x7fc0_0001),
            f32::INFINITY,
            f32::NEG_INFINITY,
        ];
        for bad in bad_values {
            let mut xs = frames.clone();
            xs[2999] = bad; // in the last, partial block
            assert_eq!(as_bytes(&xs), None, "{bad}");
        }
    }

    proptest::proptest! {
        #[test]
        fn any_float_travels_as_a_byte_exactly_when_the_byte_gives_it_back(
            bits in proptest::prop_oneof![
                proptest::prelude::any::<u32>(),
                // Integers around the byte range and their float neighbours.
                (-300i32..600, -2i32..=2)
                    .prop_map(|(i, ulp)| (i as f32).to_bits().wrapping_add_signed(ulp)),
            ]
        ) {
            let x = f32::from_bits(bits);
            let byte = (0..=255u8).find(|&b| f32::from(b).to_bits() == bits);
            proptest::prop_assert_eq!(as_bytes(&[1.0, x]), byte.map(|b| vec![1, b]));
        }
    }

    #[test]
    fn each_malformed_field_is_named() {
        let good = encode(unroll(), ORIGIN);
        type Breaker = Box<dyn Fn(&mut v1::Unroll)>;
        let cases: Vec<(&str, Breaker)> = vec![
            ("n_envs", Box::new(|m| m.n_envs = 4)),
            ("task", Box::new(|m| m.task = 8)),
            ("obs", Box::new(|m| m.obs = m.obs.slice(1..))),
            ("obs_encoding", Box::new(|m| m.obs_encoding = 7)),
            (
                "actions",
                Box::new(|m| m.actions = u32_bytes([0, 1, 3, 0, 0, 0].into_iter())),
            ),
            (
                "dones",
                Box::new(|m| m.dones = Bytes::from_static(&[0, 0, 2, 0, 0, 0])),
            ),
            (
                "rewards",
                Box::new(|m| m.rewards = f32_bytes(vec![f32::NAN; 6])),
            ),
            (
                "episode_envs",
                Box::new(|m| m.episode_envs = u32_bytes([1, 7].into_iter())),
            ),
        ];
        for (field, break_it) in cases {
            let mut m = good.clone();
            break_it(&mut m);
            let err = decode(&m, &shape()).unwrap_err().to_string();
            assert!(err.contains(field), "{field}: {err}");
        }
    }
}
