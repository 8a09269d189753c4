//! A numpy-compatible `Generator(PCG64(SeedSequence(seed)))`, as gym 0.24's
//! `seeding.np_random(seed)` builds it (SPEC §6.2).
//!
//! Only what `gym_minigrid`'s crossing generator draws is provided, each with
//! numpy's exact algorithm so that a layout matches for *any* seed:
//! [`Generator::shuffle`] (numpy's `random_interval` rejection sampler),
//! [`Generator::choice_range`] / [`Generator::integers`] (the int64 path of
//! `integers`, i.e. Lemire's method on 32 or 64 bits) and [`Generator::random`].
//! numpy's "masked" bounded-integer variant is not used by `Generator.integers`
//! (it always passes `use_masked = False`), so it is not ported.

/// numpy's `SeedSequence` with the default pool size of 4 words and no spawn key.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SeedSequence {
    pool: [u32; POOL_SIZE],
}

const POOL_SIZE: usize = 4;
const INIT_A: u32 = 0x43b0_d7e5;
const MULT_A: u32 = 0x931e_8875;
const INIT_B: u32 = 0x8b51_f9dd;
const MULT_B: u32 = 0x58f3_8ded;
const MIX_MULT_L: u32 = 0xca01_f9dd;
const MIX_MULT_R: u32 = 0x4973_f715;
const XSHIFT: u32 = 16;

/// One step of numpy's `hashmix`; `hash_const` is the running multiplier.
fn hashmix(value: u32, hash_const: &mut u32) -> u32 {
    let mut v = value ^ *hash_const;
    *hash_const = hash_const.wrapping_mul(MULT_A);
    v = v.wrapping_mul(*hash_const);
    v ^ (v >> XSHIFT)
}

fn mix(x: u32, y: u32) -> u32 {
    let r = MIX_MULT_L
        .wrapping_mul(x)
        .wrapping_sub(MIX_MULT_R.wrapping_mul(y));
    r ^ (r >> XSHIFT)
}

impl SeedSequence {
    /// `SeedSequence(seed)` for a non-negative Python int that fits in 64 bits.
    pub fn new(seed: u64) -> Self {
        Self::from_entropy(&int_to_words(seed))
    }

    /// `SeedSequence(entropy)` from the entropy already split into 32-bit words
    /// (least significant first, as numpy's `_coerce_to_uint32_array` does).
    pub fn from_entropy(entropy: &[u32]) -> Self {
        let mut hash_const = INIT_A;
        let mut pool = [0u32; POOL_SIZE];
        for (i, slot) in pool.iter_mut().enumerate() {
            *slot = hashmix(entropy.get(i).copied().unwrap_or(0), &mut hash_const);
        }
        // Mix every word into every other one, so late words affect early ones;
        // each update reads the already-updated pool, as numpy does.
        for src in 0..POOL_SIZE {
            for dst in 0..POOL_SIZE {
                if src != dst {
                    let h = hashmix(pool[src], &mut hash_const);
                    pool[dst] = mix(pool[dst], h);
                }
            }
        }
        for &word in entropy.iter().skip(POOL_SIZE) {
            for slot in pool.iter_mut() {
                let h = hashmix(word, &mut hash_const);
                *slot = mix(*slot, h);
            }
        }
        SeedSequence { pool }
    }

    /// `generate_state(n_words, np.uint32)`.
    pub fn generate_state_u32(&self, n_words: usize) -> Vec<u32> {
        let mut hash_const = INIT_B;
        (0..n_words)
            .map(|i| {
                let mut v = self.pool[i % POOL_SIZE] ^ hash_const;
                hash_const = hash_const.wrapping_mul(MULT_B);
                v = v.wrapping_mul(hash_const);
                v ^ (v >> XSHIFT)
            })
            .collect()
    }

    /// `generate_state(n_words, np.uint64)`: pairs of 32-bit words, little-endian.
    pub fn generate_state_u64(&self, n_words: usize) -> Vec<u64> {
        self.generate_state_u32(2 * n_words)
            .chunks_exact(2)
            .map(|w| u64::from(w[0]) | (u64::from(w[1]) << 32))
            .collect()
    }
}

/// numpy's `_int_to_uint32_array`: 0 is `[0]`, otherwise the base-2^32 digits.
fn int_to_words(mut n: u64) -> Vec<u32> {
    if n == 0 {
        return vec![0];
    }
    let mut words = Vec::with_capacity(2);
    while n > 0 {
        words.push(n as u32);
        n >>= 32;
    }
    words
}

const PCG_MULT: u128 = 0x2360_ED05_1FC6_5DA4_4385_DF64_9FCC_F645;

/// numpy's `PCG64` bit generator (PCG XSL-RR 128/64), including the buffered
/// upper half that numpy's `next_uint32` hands out on every second call.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Pcg64 {
    state: u128,
    inc: u128,
    buffered_u32: Option<u32>,
}

impl Pcg64 {
    /// `PCG64(SeedSequence(seed))`.
    pub fn from_seed_sequence(seq: &SeedSequence) -> Self {
        let s = seq.generate_state_u64(4);
        let initstate = (u128::from(s[0]) << 64) | u128::from(s[1]);
        let initseq = (u128::from(s[2]) << 64) | u128::from(s[3]);
        Self::new(initstate, initseq)
    }

    /// `pcg64_srandom_r(initstate, initseq)`.
    pub fn new(initstate: u128, initseq: u128) -> Self {
        let mut rng = Pcg64 {
            state: 0,
            inc: (initseq << 1) | 1,
            buffered_u32: None,
        };
        rng.step();
        rng.state = rng.state.wrapping_add(initstate);
        rng.step();
        rng
    }

    fn step(&mut self) {
        self.state = self.state.wrapping_mul(PCG_MULT).wrapping_add(self.inc);
    }

    /// `next_uint64` (numpy's `random_raw`).
    pub fn next_u64(&mut self) -> u64 {
        self.step();
        let x = ((self.state >> 64) as u64) ^ (self.state as u64);
        x.rotate_right((self.state >> 122) as u32)
    }

    /// `next_uint32`: the low half of a fresh 64-bit draw, the high half kept
    /// for the next call.
    pub fn next_u32(&mut self) -> u32 {
        if let Some(hi) = self.buffered_u32.take() {
            return hi;
        }
        let n = self.next_u64();
        self.buffered_u32 = Some((n >> 32) as u32);
        n as u32
    }
}

/// `numpy.random.Generator` over [`Pcg64`], restricted to the calls the
/// crossing generator makes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Generator {
    bits: Pcg64,
}

impl Generator {
    /// `Generator(PCG64(SeedSequence(seed)))`, i.e. gym 0.24's `np_random(seed)`.
    pub fn from_seed(seed: u64) -> Self {
        Generator {
            bits: Pcg64::from_seed_sequence(&SeedSequence::new(seed)),
        }
    }

    /// The underlying bit generator.
    pub fn bit_generator(&mut self) -> &mut Pcg64 {
        &mut self.bits
    }

    /// `random()`: a double in `[0, 1)` from the top 53 bits of one draw.
    pub fn random(&mut self) -> f64 {
        (self.bits.next_u64() >> 11) as f64 * (1.0 / 9_007_199_254_740_992.0)
    }

    /// numpy's `random_interval(max)`: uniform on `0..=max` by masked rejection.
    pub fn random_interval(&mut self, max: u64) -> u64 {
        if max == 0 {
            return 0;
        }
        let mask = u64::MAX >> max.leading_zeros();
        if max <= u64::from(u32::MAX) {
            loop {
                let v = u64::from(self.bits.next_u32()) & mask;
                if v <= max {
                    return v;
                }
            }
        }
        loop {
            let v = self.bits.next_u64() & mask;
            if v <= max {
                return v;
            }
        }
    }

    /// `shuffle(x)` for a list or 1-d array: Fisher–Yates from the back with
    /// [`Generator::random_interval`].
    pub fn shuffle<T>(&mut self, x: &mut [T]) {
        for i in (1..x.len()).rev() {
            let j = self.random_interval(i as u64) as usize;
            x.swap(i, j);
        }
    }

    /// `integers(low, high)` with the default `dtype=np.int64` (`high` excluded).
    /// Returns `None` when `low >= high` (numpy raises `ValueError`).
    pub fn integers(&mut self, low: i64, high: i64) -> Option<i64> {
        if low >= high {
            return None;
        }
        let rng = high.wrapping_sub(low).wrapping_sub(1) as u64;
        Some(low.wrapping_add(self.bounded_u64(rng) as i64))
    }

    /// `choice(range(lo, hi))` with replacement and no `p`: `lo + integers(0, hi - lo)`.
    /// Returns `None` for an empty range (numpy raises `ValueError`).
    pub fn choice_range(&mut self, lo: i64, hi: i64) -> Option<i64> {
        let n = hi.checked_sub(lo).filter(|&n| n > 0)?;
        Some(lo + self.integers(0, n)?)
    }

    /// numpy's `random_bounded_uint64_fill` for one value: uniform on `0..=rng`.
    fn bounded_u64(&mut self, rng: u64) -> u64 {
        if rng == 0 {
            0
        } else if rng < u64::from(u32::MAX) {
            u64::from(self.bounded_lemire_u32(rng as u32))
        } else if rng == u64::from(u32::MAX) {
            u64::from(self.bits.next_u32())
        } else if rng == u64::MAX {
            self.bits.next_u64()
        } else {
            self.bounded_lemire_u64(rng)
        }
    }

    /// `buffered_bounded_lemire_uint32`; `rng < u32::MAX`.
    fn bounded_lemire_u32(&mut self, rng: u32) -> u32 {
        let rng_excl = rng + 1;
        let mut m = u64::from(self.bits.next_u32()) * u64::from(rng_excl);
        let mut leftover = m as u32;
        if leftover < rng_excl {
            let threshold = (u32::MAX - rng) % rng_excl;
            while leftover < threshold {
                m = u64::from(self.bits.next_u32()) * u64::from(rng_excl);
                leftover = m as u32;
            }
        }
        (m >> 32) as u32
    }

    /// `bounded_lemire_uint64`; `rng < u64::MAX`.
    fn bounded_lemire_u64(&mut self, rng: u64) -> u64 {
        let rng_excl = rng + 1;
        let mut m = u128::from(self.bits.next_u64()) * u128::from(rng_excl);
        let mut leftover = m as u64;
        if leftover < rng_excl {
            let threshold = (u64::MAX - rng) % rng_excl;
            while leftover < threshold {
                m = u128::from(self.bits.next_u64()) * u128::from(rng_excl);
                leftover = m as u64;
            }
        }
        (m >> 64) as u64
    }
}

#[cfg(test)]
mod tests {
    //! Reference values were produced with numpy 1.23.5 (the numpy of the
    //! paper's environment) in a scratch virtualenv; see the module docs.
    use super::*;

    #[test]
    fn seed_sequence_state_matches_numpy() {
        // np.random.SeedSequence(860).generate_state(4, np.uint64)
        assert_eq!(
            SeedSequence::new(860).generate_state_u64(4),
            [
                0xecc1_0c37_47df_75a3,
                0x3a22_6a06_d68f_17f8,
                0x720e_d5e8_bd38_58b4,
                0x5d85_5611_ee23_aa34
            ]
        );
    }

    #[test]
    fn pcg64_raw_stream_matches_numpy() {
        // PCG64(SeedSequence(860)).random_raw(3)
        let mut g = Generator::from_seed(860);
        let raw: Vec<u64> = (0..3).map(|_| g.bit_generator().next_u64()).collect();
        assert_eq!(
            raw,
            [15576860554009508796, 17008459592535075513, 16510097668544308553]
        );
    }

    #[test]
    fn seed_sequence_handles_wide_and_long_entropy() {
        // SeedSequence(s).generate_state(4, np.uint64)[0] and PCG64(...).random_raw()
        let cases: [(u64, u64, u64); 5] = [
            (0, 0xdb2c_d7e7_b0f4_78be, 11749869230777074271),
            (1, 0x672d_8ee5_6d67_91ff, 9441442522235856127),
            (1 << 32, 0x50ff_846c_ec53_f444, 16412783775159424549),
            (u64::MAX, 0xaebc_a151_928c_ad0d, 12544278110101001871),
            (123456789012345, 0xa571_9807_3fc4_a556, 9776902893865078502),
        ];
        for (seed, state0, raw0) in cases {
            assert_eq!(SeedSequence::new(seed).generate_state_u64(4)[0], state0, "seed {seed}");
            let mut g = Generator::from_seed(seed);
            assert_eq!(g.bit_generator().next_u64(), raw0, "seed {seed}");
        }
        // SeedSequence([1, 2, 3, 4, 5, 6]): words past the pool size are mixed in.
        assert_eq!(
            SeedSequence::from_entropy(&[1, 2, 3, 4, 5, 6]).generate_state_u64(4),
            [
                0xebcd_001d_1d1b_ca21,
                0xcfea_83a4_b202_608b,
                0x9b21_dd81_e4fc_f5b6,
                0x1b5d_d0a3_08e2_670b
            ]
        );
        // generate_state(3, np.uint32)
        assert_eq!(
            SeedSequence::new(860).generate_state_u32(3),
            [0x47df_75a3, 0xecc1_0c37, 0xd68f_17f8]
        );
    }

    #[test]
    fn integers_match_numpy_on_both_lemire_paths() {
        // g = Generator(PCG64(860)); [g.integers(0, n) for n in ...]
        let mut g = Generator::from_seed(860);
        let bounds: [i64; 12] = [
            1,
            2,
            3,
            5,
            6,
            7,
            1000,
            (1 << 31) + 3,
            (1 << 32) - 1,
            1 << 32,
            (1 << 32) + 1,
            (1 << 62) + 12345,
        ];
        let expected: [i64; 12] = [
            0,
            1,
            2,
            2,
            5,
            6,
            895,
            1308557563,
            1705945769,
            891013378,
            384630001,
            56628510697925393,
        ];
        let got: Vec<i64> = bounds.iter().map(|&n| g.integers(0, n).unwrap()).collect();
        assert_eq!(got, expected);
    }

    #[test]
    fn random_matches_numpy() {
        // Generator(PCG64(861)).random() x3, as float.hex()
        let mut g = Generator::from_seed(861);
        let expected = [
            f64::from_bits(0x3feb_ee21_5a1a_d36a),
            f64::from_bits(0x3fd1_fa99_79bf_08e4),
            f64::from_bits(0x3fa0_abdf_1ccc_f5d0),
        ];
        for e in expected {
            assert_eq!(g.random().to_bits(), e.to_bits());
        }
    }

    #[test]
    fn shuffle_and_choice_match_numpy() {
        // g = Generator(PCG64(862)); l = list(range(10)); g.shuffle(l);
        // [g.choice(range(3, 8)) for _ in range(5)]
        let mut g = Generator::from_seed(862);
        let mut l: Vec<u32> = (0..10).collect();
        g.shuffle(&mut l);
        assert_eq!(l, [8, 0, 3, 4, 1, 9, 6, 7, 5, 2]);
        let picks: Vec<i64> = (0..5).map(|_| g.choice_range(3, 8).unwrap()).collect();
        assert_eq!(picks, [7, 3, 4, 5, 3]);
    }

    #[test]
    fn next_u32_hands_out_both_halves() {
        let mut a = Generator::from_seed(7);
        let mut b = a.clone();
        let n = a.bit_generator().next_u64();
        assert_eq!(b.bit_generator().next_u32(), n as u32);
        assert_eq!(b.bit_generator().next_u32(), (n >> 32) as u32);
    }

    #[test]
    fn int_to_words_splits_little_endian() {
        assert_eq!(int_to_words(0), [0]);
        assert_eq!(int_to_words(860), [860]);
        assert_eq!(int_to_words(1 << 32), [0, 1]);
        assert_eq!(int_to_words(u64::MAX), [u32::MAX, u32::MAX]);
    }

    #[test]
    fn bounded_draws_stay_in_range() {
        let mut g = Generator::from_seed(3);
        for n in [1i64, 2, 3, 7, 1 << 31, (1 << 32) + 5, i64::MAX] {
            for _ in 0..50 {
                let v = g.integers(0, n).unwrap();
                assert!((0..n).contains(&v), "{v} outside 0..{n}");
            }
        }
        for max in [1u64, 5, 1 << 40] {
            for _ in 0..50 {
                assert!(g.random_interval(max) <= max);
            }
        }
        assert_eq!(g.integers(3, 3), None);
        assert_eq!(g.choice_range(5, 4), None);
    }

    #[test]
    fn one_value_ranges_draw_nothing() {
        let mut g = Generator::from_seed(11);
        let before = g.clone();
        assert_eq!(g.choice_range(4, 5), Some(4));
        assert_eq!(g.random_interval(0), 0);
        assert_eq!(g, before);
    }
}
