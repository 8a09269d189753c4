//! Replay memory of single-env unrolls for the IMPALA baselines (SPEC §5.3–5.5; CORA's
//! file-backed per-actor buffers): rings sized in frames, filled first-in-first-out
//! (online EWC, P&C), sampled as CORA samples them — a uniformly random ring, then a
//! uniformly random filled entry of it.
//!
//! CORA keys its rings by the actor that wrote the unroll. Here the learner fills them
//! with the env columns it consumes, in turn (column c of the run's n goes to ring
//! c mod n): with actors that produce at the same rate, as the original's do, every ring
//! holds the same stretch of recent experience and the sampled distribution is the same.
//!
//! Observations are stored compactly: the leading `u8_prefix` values of every row (a
//! ProcGen frame, integers 0..255 held as f32) as bytes when every one of them is such an
//! integer, the rest of the row (previous reward and action) as f32. The packing is
//! lossless; an unroll that does not fit it is stored as f32 and counted.

use rand::Rng;

use transport::Unroll;

use crate::bytes::{Reader, put};

/// One env column's unroll, `T` steps and `T + 1` observation rows.
#[derive(Clone, Debug, PartialEq)]
pub struct Stored {
    pub task: usize,
    pub policy_version: u64,
    obs: Frames,
    pub actions: Vec<usize>,
    pub log_probs: Vec<f32>,
    pub values: Vec<f32>,
    pub rewards: Vec<f32>,
    pub dones: Vec<bool>,
    /// The behaviour logits `[T][A]` and the lead's logits `[A]` and value (`[1]`), where the
    /// unroll kept them ([`Unroll::logits`]); empty otherwise.
    pub logits: Vec<f32>,
    pub lead_logits: Vec<f32>,
    pub lead_value: Vec<f32>,
}

#[derive(Clone, Debug, PartialEq)]
enum Frames {
    /// Row prefixes as bytes (`[T + 1][prefix]`), the rest of each row as f32.
    Packed { prefix: Vec<u8>, rest: Vec<f32> },
    /// Rows as they came.
    Plain(Vec<f32>),
}

impl Stored {
    /// Column `b` of `u`, its rows' first `u8_prefix` values packed as bytes where lossless.
    pub fn column(u: &Unroll, b: usize, u8_prefix: usize) -> Self {
        let mut entry = Self {
            task: 0,
            policy_version: 0,
            obs: Frames::Plain(Vec::new()),
            actions: Vec::new(),
            log_probs: Vec::new(),
            values: Vec::new(),
            rewards: Vec::new(),
            dones: Vec::new(),
            logits: Vec::new(),
            lead_logits: Vec::new(),
            lead_value: Vec::new(),
        };
        entry.refill(u, b, u8_prefix);
        entry
    }

    /// [`Stored::column`] into this entry's own buffers: a full ring replaces its entries
    /// without allocating (a ProcGen entry is a quarter of a megabyte).
    pub fn refill(&mut self, u: &Unroll, b: usize, u8_prefix: usize) {
        let (n, d, t_len, a) = (u.n_envs, u.obs_len, u.unroll_len, u.logit_width());
        let rows = || (0..=t_len).map(move |t| &u.obs[(t * n + b) * d..(t * n + b + 1) * d]);
        let prefix = u8_prefix.min(d);
        let old = std::mem::replace(&mut self.obs, Frames::Plain(Vec::new()));
        let (mut bytes, mut rest) = match old {
            Frames::Packed { prefix, rest } => (prefix, rest),
            Frames::Plain(x) => (Vec::new(), x),
        };
        bytes.clear();
        rest.clear();
        // Packed as it goes; the first value a byte cannot hold sends the rows to f32.
        let packed = prefix > 0
            && rows().all(|row| {
                rest.extend_from_slice(&row[prefix..]);
                transport::codec::extend_as_bytes(&mut bytes, &row[..prefix])
            });
        self.obs = if packed {
            Frames::Packed {
                prefix: bytes,
                rest,
            }
        } else {
            let mut plain = rest;
            plain.clear();
            rows().for_each(|row| plain.extend_from_slice(row));
            Frames::Plain(plain)
        };
        let steps = |xs: &[f32], out: &mut Vec<f32>| {
            out.clear();
            out.extend((0..t_len).map(|t| xs[t * n + b]));
        };
        self.task = u.task;
        self.policy_version = u.policy_version;
        self.actions.clear();
        self.actions
            .extend((0..t_len).map(|t| u.actions[t * n + b]));
        steps(&u.log_probs, &mut self.log_probs);
        steps(&u.rewards, &mut self.rewards);
        self.values.clear();
        self.values.extend((0..=t_len).map(|t| u.values[t * n + b]));
        self.dones.clear();
        self.dones.extend((0..t_len).map(|t| u.dones[t * n + b]));
        self.logits.clear();
        for t in 0..t_len {
            self.logits
                .extend_from_slice(&u.logits[(t * n + b) * a..(t * n + b + 1) * a]);
        }
        self.lead_logits.clear();
        self.lead_logits
            .extend_from_slice(&u.lead_logits[b * a..(b + 1) * a]);
        self.lead_value.clear();
        self.lead_value.extend(u.lead_values.get(b).copied());
    }

    /// Actions of the kept behaviour logits (0: none kept).
    pub fn logit_width(&self) -> usize {
        self.lead_logits.len()
    }

    pub fn unroll_len(&self) -> usize {
        self.actions.len()
    }

    /// Whether the observations are held as bytes.
    pub fn is_packed(&self) -> bool {
        matches!(self.obs, Frames::Packed { .. })
    }

    /// Bytes of memory the entry's arrays take.
    pub fn bytes(&self) -> usize {
        let obs = match &self.obs {
            Frames::Packed { prefix, rest } => prefix.len() + 4 * rest.len(),
            Frames::Plain(x) => 4 * x.len(),
        };
        obs + 8 * self.actions.len()
            + 4 * (self.log_probs.len() + self.values.len() + self.rewards.len())
            + 4 * (self.logits.len() + self.lead_logits.len() + self.lead_value.len())
            + self.dones.len()
    }

    /// Observation row `t` appended to `out`.
    fn push_row(&self, t: usize, obs_len: usize, out: &mut Vec<f32>) {
        match &self.obs {
            Frames::Packed { prefix, rest } => {
                let p = prefix.len() / (self.unroll_len() + 1);
                let r = obs_len - p;
                out.extend(prefix[t * p..(t + 1) * p].iter().map(|&x| f32::from(x)));
                out.extend_from_slice(&rest[t * r..(t + 1) * r]);
            }
            Frames::Plain(x) => out.extend_from_slice(&x[t * obs_len..(t + 1) * obs_len]),
        }
    }
}

/// Unrolls `picks` of `entries`, as one unroll with a column each (time-major, as the
/// learner's batches), on the task and policy version of the first.
pub fn gather(entries: &[&Stored], obs_len: usize) -> Result<Unroll, String> {
    let first = entries.first().ok_or("no replayed unrolls to gather")?;
    let (t_len, n) = (first.unroll_len(), entries.len());
    if let Some(bad) = entries.iter().find(|e| e.unroll_len() != t_len) {
        return Err(format!(
            "replayed unrolls of T = {} and {t_len} cannot share a batch",
            bad.unroll_len()
        ));
    }
    let a = first.logit_width();
    if entries.iter().any(|e| e.logit_width() != a) {
        return Err(
            "replayed unrolls with and without behaviour logits cannot share a batch".into(),
        );
    }
    let mut u = Unroll::with_capacity(first.task, first.policy_version, t_len, n, obs_len);
    for e in entries {
        u.lead_logits.extend_from_slice(&e.lead_logits);
        u.lead_values.extend_from_slice(&e.lead_value);
    }
    for t in 0..=t_len {
        for e in entries {
            e.push_row(t, obs_len, &mut u.obs);
            u.values.push(e.values[t]);
            if t < t_len {
                u.actions.push(e.actions[t]);
                u.log_probs.push(e.log_probs[t]);
                u.rewards.push(e.rewards[t]);
                u.dones.push(e.dones[t]);
                u.logits.extend_from_slice(&e.logits[t * a..(t + 1) * a]);
            }
        }
    }
    u.validate()?;
    Ok(u)
}

/// How a run's replay is laid out: its frames over one ring per env column of the run,
/// ProcGen frames as bytes. The rings are made when the first batch shows the rows' width.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RingPlan {
    pub frames: u64,
    pub unroll_len: usize,
    pub n_rings: usize,
    /// Rows are a frame and two floats (the previous reward and action): pack the frame.
    pub frames_are_bytes: bool,
}

impl RingPlan {
    /// `frames` over the env columns of `cfg`'s IMPALA actors.
    pub fn of(cfg: &crate::config::RunConfig, frames: u64) -> Self {
        let im = &cfg.impala;
        Self {
            frames,
            unroll_len: im.unroll_len,
            n_rings: im.n_actors * im.envs_per_actor,
            frames_are_bytes: cfg.curriculum == "procgen",
        }
    }

    /// Empty rings for rows of `obs_len` values.
    pub fn rings(&self, obs_len: usize) -> Result<Rings, String> {
        let prefix = if self.frames_are_bytes {
            obs_len.saturating_sub(2)
        } else {
            0
        };
        Rings::new(self.frames, self.unroll_len, self.n_rings, obs_len, prefix)
    }

    /// Pushes `batch`'s env columns into `rings` (FIFO), making them on the first batch.
    /// `what` names the method's replay in errors (its config field for the sizing).
    pub fn push_fifo(
        &self,
        rings: &mut Option<Rings>,
        batch: &Unroll,
        what: &str,
    ) -> Result<(), crate::Error> {
        let rings = match rings {
            Some(r) => r,
            None => {
                let made = self
                    .rings(batch.obs_len)
                    .map_err(|e| crate::ErrorKind::Network(format!("{what}.replay_frames: {e}")))?;
                rings.insert(made)
            }
        };
        rings
            .push(batch)
            .map_err(|e| crate::ErrorKind::Network(format!("{what} replay: {e}")).into())
    }
}

/// First-in-first-out rings of [`Stored`] unrolls, sized in frames.
#[derive(Clone, Debug, PartialEq)]
pub struct Rings {
    per_ring: usize,
    obs_len: usize,
    u8_prefix: usize,
    rings: Vec<Vec<Stored>>,
    /// Unrolls ever written to each ring; the next one goes to `written % per_ring`.
    written: Vec<u64>,
    /// Reservoir rings: each entry's key u (CORA's `reservoir_val`); empty for FIFO rings.
    keys: Vec<Vec<f32>>,
    /// The ring the next column goes to.
    next: usize,
    /// Unrolls that could not be packed as bytes.
    pub unpacked: u64,
}

impl Rings {
    /// `n_rings` rings of `frames / (unroll_len · n_rings)` unrolls each (CORA's
    /// `replay_buffer_frames // (unroll_length · num_actors)`).
    pub fn new(
        frames: u64,
        unroll_len: usize,
        n_rings: usize,
        obs_len: usize,
        u8_prefix: usize,
    ) -> Result<Self, String> {
        let per_ring = (frames / (unroll_len.max(1) * n_rings.max(1)) as u64) as usize;
        if per_ring == 0 || n_rings == 0 {
            return Err(format!(
                "a replay of {frames} frames holds no unroll of {unroll_len} steps in each of \
                 {n_rings} rings"
            ));
        }
        Ok(Self {
            per_ring,
            obs_len,
            u8_prefix,
            rings: vec![Vec::new(); n_rings],
            written: vec![0; n_rings],
            keys: vec![Vec::new(); n_rings],
            next: 0,
            unpacked: 0,
        })
    }

    /// CLEAR's reservoir step (CORA `on_act_unroll_complete`) for an entry of key `u`
    /// (drawn from U(0.001, 1)): the ring's first free slot while it has one, else the slot
    /// of the smallest key if `u` is larger, else nowhere. Returns the slot.
    pub fn insert_reservoir(&mut self, ring: usize, entry: Stored, u: f64) -> Option<usize> {
        self.written[ring] += 1;
        let slot = self.reservoir_slot(ring, u)?;
        if slot == self.rings[ring].len() {
            self.rings[ring].push(entry);
            self.keys[ring].push(u as f32);
        } else {
            self.rings[ring][slot] = entry;
            self.keys[ring][slot] = u as f32;
        }
        Some(slot)
    }

    /// Where the reservoir rule puts an entry of key `u` in `ring` (its length: appended).
    fn reservoir_slot(&self, ring: usize, u: f64) -> Option<usize> {
        let keys = &self.keys[ring];
        if keys.len() < self.per_ring {
            return Some(keys.len());
        }
        // The first smallest key, as numpy's argmin; u is compared unrounded, as torch does.
        let (slot, &min) = keys
            .iter()
            .enumerate()
            .min_by(|a, b| a.1.total_cmp(b.1).then(a.0.cmp(&b.0)))
            .expect("a full ring has entries");
        (u > f64::from(min)).then_some(slot)
    }

    /// Every env column of `u` into the next ring in turn by the reservoir rule, each with a
    /// key drawn from `rng` (U(0.001, 1), numpy's `uniform`).
    pub fn push_reservoir(&mut self, u: &Unroll, rng: &mut impl Rng) -> Result<(), String> {
        self.check(u)?;
        for b in 0..u.n_envs {
            let key = 0.001 + (1.0 - 0.001) * rng.random::<f64>();
            let r = self.next;
            self.next = (r + 1) % self.rings.len();
            self.written[r] += 1;
            let Some(slot) = self.reservoir_slot(r, key) else {
                continue;
            };
            let entry = if slot == self.rings[r].len() {
                self.rings[r].push(Stored::column(u, b, self.u8_prefix));
                self.keys[r].push(key as f32);
                &self.rings[r][slot]
            } else {
                self.keys[r][slot] = key as f32;
                let old = &mut self.rings[r][slot];
                old.refill(u, b, self.u8_prefix);
                old
            };
            self.unpacked += u64::from(self.u8_prefix > 0 && !entry.is_packed());
        }
        Ok(())
    }

    /// CLEAR's draw (`get_batch_for_training`): `n` distinct random rings and a random entry
    /// of each that holds any.
    pub fn sample_distinct(&self, n: usize, rng: &mut impl Rng) -> Vec<(usize, usize)> {
        let mut rings: Vec<usize> = (0..self.rings.len()).collect();
        (0..n.min(rings.len()))
            .filter_map(|_| {
                let r = rings.remove(rng.random_range(0..rings.len()));
                let held = self.rings[r].len();
                (held > 0).then(|| (r, rng.random_range(0..held)))
            })
            .collect()
    }

    fn check(&self, u: &Unroll) -> Result<(), String> {
        if u.obs_len != self.obs_len || u.action_dim != 0 {
            return Err(format!(
                "the replay holds discrete-action unrolls of obs_len {}; this one has obs_len \
                 {} and action_dim {}",
                self.obs_len, u.obs_len, u.action_dim
            ));
        }
        Ok(())
    }

    pub fn n_rings(&self) -> usize {
        self.rings.len()
    }

    pub fn per_ring(&self) -> usize {
        self.per_ring
    }

    /// Ring `ring`'s reservoir keys, by slot (empty for a FIFO ring).
    pub fn keys(&self, ring: usize) -> &[f32] {
        &self.keys[ring]
    }

    /// Frames held (steps of the stored unrolls).
    pub fn frames(&self) -> u64 {
        self.rings
            .iter()
            .flatten()
            .map(|e| e.unroll_len() as u64)
            .sum()
    }

    /// Bytes of memory the stored arrays take.
    pub fn bytes(&self) -> usize {
        self.rings.iter().flatten().map(Stored::bytes).sum()
    }

    /// Writes every env column of `u`, each into the next ring in turn.
    pub fn push(&mut self, u: &Unroll) -> Result<(), String> {
        self.check(u)?;
        for b in 0..u.n_envs {
            let r = self.next;
            let slot = (self.written[r] % self.per_ring as u64) as usize;
            let entry = match self.rings[r].get_mut(slot) {
                Some(old) => {
                    old.refill(u, b, self.u8_prefix);
                    old
                }
                None => {
                    self.rings[r].push(Stored::column(u, b, self.u8_prefix));
                    self.rings[r].last().expect("pushed")
                }
            };
            self.unpacked += u64::from(self.u8_prefix > 0 && !entry.is_packed());
            self.written[r] += 1;
            self.next = (r + 1) % self.rings.len();
        }
        Ok(())
    }

    /// CORA's draw (`_sample_from_task_replay_buffer`): `n` times a uniformly random ring
    /// and, where it holds anything, a uniformly random entry of it. Empty rings give
    /// nothing, so fewer than `n` picks come back while the rings fill.
    pub fn sample(&self, n: usize, rng: &mut impl Rng) -> Vec<(usize, usize)> {
        (0..n)
            .filter_map(|_| {
                let r = rng.random_range(0..self.rings.len());
                let held = self.rings[r].len();
                (held > 0).then(|| (r, rng.random_range(0..held)))
            })
            .collect()
    }

    /// The entries `picks` (ring, entry) as one batch.
    pub fn batch(&self, picks: &[(usize, usize)]) -> Result<Unroll, String> {
        let entries = picks
            .iter()
            .map(|&(r, i)| {
                self.rings
                    .get(r)
                    .and_then(|ring| ring.get(i))
                    .ok_or_else(|| format!("replay entry ({r}, {i}) is not filled"))
            })
            .collect::<Result<Vec<_>, _>>()?;
        gather(&entries, self.obs_len)
    }

    /// The checkpoint layout, written an entry at a time (a replay is gigabytes: it is not
    /// copied into one buffer first).
    pub fn write_to(&self, out: &mut dyn std::io::Write) -> std::io::Result<()> {
        let mut buf = Vec::new();
        for v in [
            self.per_ring,
            self.obs_len,
            self.u8_prefix,
            self.rings.len(),
            self.next,
        ] {
            put(&mut buf, v as u64);
        }
        put(&mut buf, self.unpacked);
        for ((ring, &written), keys) in self.rings.iter().zip(&self.written).zip(&self.keys) {
            put(&mut buf, written);
            put(&mut buf, ring.len() as u64);
            for e in ring {
                write_entry(e, &mut buf);
                out.write_all(&buf)?;
                buf.clear();
            }
            put(&mut buf, keys.len() as u64);
            buf.extend(keys.iter().flat_map(|k| k.to_le_bytes()));
        }
        out.write_all(&buf)
    }

    /// From the `len` bytes of `src` that [`Rings::write_to`] wrote, read in pieces, every
    /// length checked.
    pub fn read_from(src: impl std::io::Read, len: u64) -> Result<Self, String> {
        let mut r = Reader::sized(src, len);
        let mut next_usize = || r.u64().map(|v| v as usize);
        let (per_ring, obs_len, u8_prefix, n_rings, next) = (
            next_usize()?,
            next_usize()?,
            next_usize()?,
            next_usize()?,
            next_usize()?,
        );
        // Each ring takes at least its three counts: a count past that is corrupt, and is
        // refused before anything is allocated for it.
        if per_ring == 0 || n_rings == 0 || next >= n_rings || n_rings as u64 > r.left() / 24 {
            return Err(format!(
                "replay header: {per_ring} entries per ring, {n_rings} rings, next {next}"
            ));
        }
        let unpacked = r.u64()?;
        let mut rings = Vec::with_capacity(n_rings);
        let mut written = Vec::with_capacity(n_rings);
        let mut keys = Vec::with_capacity(n_rings);
        for _ in 0..n_rings {
            written.push(r.u64()?);
            let len = r.u64()? as usize;
            if len > per_ring {
                return Err(format!("a ring holds {len} entries, more than {per_ring}"));
            }
            let ring = (0..len)
                .map(|_| read_entry(&mut r, obs_len))
                .collect::<Result<Vec<_>, _>>()?;
            let n_keys = r.u64()? as usize;
            if n_keys != 0 && n_keys != ring.len() {
                return Err(format!(
                    "a ring of {} entries has {n_keys} keys",
                    ring.len()
                ));
            }
            keys.push(r.f32s(n_keys)?);
            rings.push(ring);
        }
        r.finish()?;
        Ok(Self {
            per_ring,
            obs_len,
            u8_prefix,
            rings,
            written,
            keys,
            next,
            unpacked,
        })
    }
}

impl crate::checkpoint::Streamed for Rings {
    fn write_to(&self, out: &mut dyn std::io::Write) -> std::io::Result<()> {
        Rings::write_to(self, out)
    }
}

fn write_entry(e: &Stored, out: &mut Vec<u8>) {
    put(out, e.task as u64);
    put(out, e.policy_version);
    put(out, e.unroll_len() as u64);
    match &e.obs {
        Frames::Packed { prefix, rest } => {
            out.push(1);
            put(out, prefix.len() as u64);
            out.extend_from_slice(prefix);
            put(out, rest.len() as u64);
            out.extend(rest.iter().flat_map(|x| x.to_le_bytes()));
        }
        Frames::Plain(x) => {
            out.push(0);
            put(out, x.len() as u64);
            out.extend(x.iter().flat_map(|x| x.to_le_bytes()));
        }
    }
    out.extend(e.actions.iter().flat_map(|&a| (a as u32).to_le_bytes()));
    for xs in [&e.log_probs, &e.values, &e.rewards] {
        out.extend(xs.iter().flat_map(|x| x.to_le_bytes()));
    }
    out.extend(e.dones.iter().map(|&d| u8::from(d)));
    put(out, e.logit_width() as u64);
    for xs in [&e.logits, &e.lead_logits, &e.lead_value] {
        out.extend(xs.iter().flat_map(|x| x.to_le_bytes()));
    }
}

fn read_entry(r: &mut Reader<impl std::io::Read>, obs_len: usize) -> Result<Stored, String> {
    let task = r.u64()? as usize;
    let policy_version = r.u64()?;
    let t = r.u64()? as usize;
    let rows = t + 1;
    let obs = match r.take(1)?[0] {
        1 => {
            let n = r.u64()? as usize;
            let prefix = r.take(n)?.to_vec();
            let m = r.u64()? as usize;
            let rest = r.f32s(m)?;
            if !n.is_multiple_of(rows) || !m.is_multiple_of(rows) || n / rows + m / rows != obs_len
            {
                return Err(format!("a packed entry's rows are not {obs_len} values"));
            }
            Frames::Packed { prefix, rest }
        }
        0 => {
            let n = r.u64()? as usize;
            if n != rows * obs_len {
                return Err(format!(
                    "an entry holds {n} observation values, not {rows}·{obs_len}"
                ));
            }
            Frames::Plain(r.f32s(n)?)
        }
        tag => return Err(format!("unknown observation tag {tag}")),
    };
    let actions = (0..t)
        .map(|_| r.u32().map(|a| a as usize))
        .collect::<Result<_, _>>()?;
    let (log_probs, values, rewards) = (r.f32s(t)?, r.f32s(rows)?, r.f32s(t)?);
    let dones = r.take(t)?.iter().map(|&d| d != 0).collect();
    let a = r.u64()? as usize;
    Ok(Stored {
        task,
        policy_version,
        obs,
        actions,
        log_probs,
        values,
        rewards,
        dones,
        logits: r.f32s(t.checked_mul(a).ok_or("size overflow")?)?,
        lead_logits: r.f32s(a)?,
        lead_value: r.f32s(usize::from(a > 0))?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_pcg::Pcg64;

    /// An unroll of `n` env columns, T = 2, rows of 3 frame bytes and 2 floats.
    fn unroll(n: usize, tag: usize) -> Unroll {
        let mut u = Unroll::with_capacity(tag % 3, tag as u64, 2, n, 5);
        for t in 0..=2 {
            for b in 0..n {
                let x = (tag * 7 + t * 3 + b) as f32;
                u.obs.extend([x % 256.0, 255.0, 0.0, -0.5 * x, 3.0]);
                u.values.push(x);
                if t < 2 {
                    u.actions.push(b);
                    u.log_probs.push(-x);
                    u.rewards.push(x * 0.25);
                    u.dones.push(b == 1);
                }
            }
        }
        u
    }

    #[test]
    fn a_gathered_column_is_the_column_it_stored() {
        let u = unroll(3, 4);
        let mut rings = Rings::new(100, 2, 1, 5, 3).unwrap();
        rings.push(&u).unwrap();
        assert_eq!(rings.unpacked, 0);
        let back = rings.batch(&[(0, 1)]).unwrap();
        let n = u.n_envs;
        for t in 0..=2 {
            assert_eq!(
                back.obs[t * 5..(t + 1) * 5],
                u.obs[(t * n + 1) * 5..(t * n + 2) * 5]
            );
            assert_eq!(back.values[t], u.values[t * n + 1]);
        }
        for t in 0..2 {
            assert_eq!(back.actions[t], u.actions[t * n + 1]);
            assert_eq!(back.log_probs[t], u.log_probs[t * n + 1]);
            assert_eq!(back.rewards[t], u.rewards[t * n + 1]);
            assert_eq!(back.dones[t], u.dones[t * n + 1]);
        }
    }

    #[test]
    fn frames_that_are_not_bytes_are_kept_as_floats_and_counted() {
        let mut u = unroll(1, 0);
        u.obs[1] = 0.5;
        let mut rings = Rings::new(100, 2, 1, 5, 3).unwrap();
        rings.push(&u).unwrap();
        assert_eq!(rings.unpacked, 1);
        assert_eq!(rings.batch(&[(0, 0)]).unwrap().obs, u.obs);
    }

    fn to_bytes(rings: &Rings) -> Vec<u8> {
        let mut out = Vec::new();
        rings.write_to(&mut out).unwrap();
        out
    }

    fn from_bytes(bytes: &[u8]) -> Result<Rings, String> {
        Rings::read_from(bytes, bytes.len() as u64)
    }

    #[test]
    fn rings_fill_in_turn_and_overwrite_their_oldest_entry() {
        // 12 frames, T = 2, 2 rings: 3 entries each.
        let mut rings = Rings::new(12, 2, 2, 5, 3).unwrap();
        assert_eq!(rings.per_ring(), 3);
        for tag in 0..4 {
            rings.push(&unroll(2, tag)).unwrap();
        }
        // 8 columns over 2 rings of 3: the last write of ring 0 replaced its first entry.
        assert_eq!(rings.frames(), 12);
        let versions: Vec<u64> = rings.rings[0].iter().map(|e| e.policy_version).collect();
        assert_eq!(versions, [3, 1, 2]);
        let mut bytes = to_bytes(&rings);
        assert_eq!(from_bytes(&bytes).unwrap(), rings);
        bytes.pop();
        assert!(from_bytes(&bytes).is_err());
    }

    /// A checkpoint's replay written to a file in pieces reads back the same; a corrupt
    /// count is refused (not allocated), a cut file is an error.
    #[test]
    fn a_replay_streams_to_a_file_and_back() {
        use std::io::Write;
        let mut rings = Rings::new(40, 2, 2, 5, 3).unwrap();
        let mut rng = Pcg64::seed_from_u64(5);
        for tag in 0..6 {
            rings.push_reservoir(&unroll(2, tag), &mut rng).unwrap();
        }
        let path = std::env::temp_dir().join(format!("maskrl-replay-{}.bin", std::process::id()));
        let mut out = std::io::BufWriter::new(std::fs::File::create(&path).unwrap());
        rings.write_to(&mut out).unwrap();
        out.flush().unwrap();
        drop(out);
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(bytes, to_bytes(&rings));
        let file = std::fs::File::open(&path).unwrap();
        let back = Rings::read_from(std::io::BufReader::new(file), bytes.len() as u64);
        assert_eq!(back.unwrap(), rings);
        std::fs::remove_file(&path).unwrap();

        let mut huge = bytes.clone();
        huge[24..32].copy_from_slice(&u64::MAX.to_le_bytes()); // the ring count
        assert!(from_bytes(&huge).unwrap_err().contains("rings"));
        let cut = &bytes[..bytes.len() - 7];
        assert!(from_bytes(cut).unwrap_err().contains("truncated"));
        // Told more bytes than the source holds: the read fails, it does not hang or panic.
        assert!(Rings::read_from(cut, bytes.len() as u64).is_err());
    }

    #[test]
    fn procgen_frames_take_a_byte_a_value() {
        // T = 20 steps of 64·64·3 frames and the two floats: 21 rows per 20 frames held.
        let (t_len, frame) = (20, 64 * 64 * 3);
        let mut u = Unroll::with_capacity(0, 0, t_len, 2, frame + 2);
        for i in 0..(t_len + 1) * 2 {
            u.obs
                .extend((0..frame).map(|k| ((k * 31 + i) % 256) as f32));
            u.obs.extend([0.5, 3.0]);
            u.values.push(0.0);
        }
        u.actions = vec![1; t_len * 2];
        u.log_probs = vec![-1.0; t_len * 2];
        u.rewards = vec![0.0; t_len * 2];
        u.dones = vec![false; t_len * 2];
        let mut rings = Rings::new(1_000_000, t_len, 2, frame + 2, frame).unwrap();
        rings.push(&u).unwrap();
        assert_eq!((rings.frames(), rings.unpacked), (40, 0));
        let ratio = rings.bytes() as f64 / (rings.frames() as f64 * frame as f64);
        assert!((1.05..1.06).contains(&ratio), "{ratio}");
    }

    #[test]
    fn the_reservoir_fills_then_replaces_its_smallest_key_with_a_larger_one() {
        let mut rings = Rings::new(4, 2, 1, 5, 3).unwrap();
        let entry = |tag| Stored::column(&unroll(1, tag), 0, 3);
        assert_eq!(rings.insert_reservoir(0, entry(0), 0.5), Some(0));
        assert_eq!(rings.insert_reservoir(0, entry(1), 0.2), Some(1));
        assert_eq!(rings.insert_reservoir(0, entry(2), 0.1), None);
        assert_eq!(rings.insert_reservoir(0, entry(3), 0.3), Some(1));
        assert_eq!(rings.insert_reservoir(0, entry(4), 0.9), Some(1));
        assert_eq!(rings.keys[0], [0.5, 0.9]);
        let versions: Vec<u64> = rings.rings[0].iter().map(|e| e.policy_version).collect();
        assert_eq!(versions, [0, 4]);
        assert_eq!(from_bytes(&to_bytes(&rings)).unwrap(), rings);
        let mut rng = Pcg64::seed_from_u64(3);
        let mut many = Rings::new(100, 2, 4, 5, 3).unwrap();
        many.push_reservoir(&unroll(3, 0), &mut rng).unwrap();
        let picks = many.sample_distinct(4, &mut rng);
        assert_eq!(picks.len(), 3, "one ring is empty");
        let mut seen: Vec<usize> = picks.iter().map(|p| p.0).collect();
        seen.sort_unstable();
        seen.dedup();
        assert_eq!(seen.len(), 3);
    }

    #[test]
    fn samples_skip_empty_rings() {
        let mut rings = Rings::new(1000, 2, 4, 5, 3).unwrap();
        rings.push(&unroll(1, 0)).unwrap();
        let picks = rings.sample(64, &mut Pcg64::seed_from_u64(1));
        assert!(!picks.is_empty() && picks.len() < 64);
        assert!(picks.iter().all(|&p| p == (0, 0)));
        assert!(Rings::new(3, 2, 2, 5, 3).is_err());
    }
}
