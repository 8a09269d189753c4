//! numpy's legacy `RandomState` (MT19937), restricted to the draws CT-graph makes.
//!
//! The algorithms follow numpy's C sources (`mt19937.c`, `distributions.c`,
//! `_bounded_integers.pyx`) so that every stream position matches:
//! - integer seeding is `init_genrand(seed)` (`mt19937_seed`);
//! - `randint(low, high)` draws on the closed interval `[low, high − 1]` by masked
//!   rejection: `v = next_u32 & mask`, retried while `v > range`; a range of 0 draws
//!   nothing;
//! - `rand()` / `random_sample()` is `((a >> 5)·67108864 + (b >> 6)) / 2^53`.

const N: usize = 624;
const M: usize = 397;
const MATRIX_A: u32 = 0x9908_b0df;
const UPPER_MASK: u32 = 0x8000_0000;
const LOWER_MASK: u32 = 0x7fff_ffff;

/// One MT19937 stream with numpy `RandomState` semantics.
#[derive(Clone)]
pub struct Mt19937 {
    key: [u32; N],
    pos: usize,
}

impl std::fmt::Debug for Mt19937 {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Mt19937").field("pos", &self.pos).finish_non_exhaustive()
    }
}

impl Mt19937 {
    /// A stream seeded like `np.random.RandomState(seed)`.
    pub fn new(seed: u32) -> Self {
        let mut rng = Mt19937 {
            key: [0; N],
            pos: N,
        };
        rng.seed(seed);
        rng
    }

    /// Re-seeds like `RandomState.seed(seed)` with an integer seed (`init_genrand`).
    pub fn seed(&mut self, seed: u32) {
        let mut s = seed;
        for (i, k) in self.key.iter_mut().enumerate() {
            *k = s;
            s = 1_812_433_253u32
                .wrapping_mul(s ^ (s >> 30))
                .wrapping_add(i as u32 + 1);
        }
        self.pos = N;
    }

    /// numpy's `pos`: the index of the next word in the current block (624 right
    /// after seeding; the number of words drawn since seeding while that is < 624).
    pub fn pos(&self) -> usize {
        self.pos
    }

    /// `genrand_int32`.
    #[inline]
    pub fn next_u32(&mut self) -> u32 {
        if self.pos == N {
            self.generate();
        }
        let mut y = self.key[self.pos];
        self.pos += 1;
        y ^= y >> 11;
        y ^= (y << 7) & 0x9d2c_5680;
        y ^= (y << 15) & 0xefc6_0000;
        y ^ (y >> 18)
    }

    /// `mt19937_next64`: the first word is the high half (GCC evaluates the two
    /// calls of numpy's expression left to right).
    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        let hi = u64::from(self.next_u32());
        let lo = u64::from(self.next_u32());
        (hi << 32) | lo
    }

    /// `RandomState.rand()` / `random_sample()`: a double in `[0, 1)` from two words.
    #[inline]
    pub fn random_sample(&mut self) -> f64 {
        let a = f64::from(self.next_u32() >> 5);
        let b = f64::from(self.next_u32() >> 6);
        (a * 67_108_864.0 + b) / 9_007_199_254_740_992.0
    }

    /// `RandomState.randint(low, high)` for one value in `[low, high)`; `None` where
    /// numpy raises `ValueError` (`low >= high`).
    pub fn randint(&mut self, low: i64, high: i64) -> Option<i64> {
        if low >= high {
            return None;
        }
        let rng = (high - 1).wrapping_sub(low) as u64;
        Some(self.bounded(low, rng))
    }

    /// `RandomState.randint(low, high, size=out.len())`, filling `out` in order.
    /// Returns `false` (drawing nothing) where numpy raises `ValueError`.
    pub fn randint_fill(&mut self, low: i64, high: i64, out: &mut [i64]) -> bool {
        if low >= high {
            return false;
        }
        let rng = (high - 1).wrapping_sub(low) as u64;
        for v in out {
            *v = self.bounded(low, rng);
        }
        true
    }

    /// `random_bounded_uint64_fill` for one value: `off + v` with `v` uniform in the
    /// closed interval `[0, rng]`, by masked rejection (numpy's legacy choice).
    #[inline]
    pub fn bounded(&mut self, off: i64, rng: u64) -> i64 {
        let v = if rng == 0 {
            0
        } else if rng <= u64::from(u32::MAX) {
            if rng == u64::from(u32::MAX) {
                u64::from(self.next_u32())
            } else {
                let mask = gen_mask(rng) as u32;
                loop {
                    let v = u64::from(self.next_u32() & mask);
                    if v <= rng {
                        break v;
                    }
                }
            }
        } else if rng == u64::MAX {
            self.next_u64()
        } else {
            let mask = gen_mask(rng);
            loop {
                let v = self.next_u64() & mask;
                if v <= rng {
                    break v;
                }
            }
        };
        (off as u64).wrapping_add(v) as i64
    }

    fn generate(&mut self) {
        let k = &mut self.key;
        let twist = |y: u32| (y >> 1) ^ (0u32.wrapping_sub(y & 1) & MATRIX_A);
        for i in 0..N - M {
            let y = (k[i] & UPPER_MASK) | (k[i + 1] & LOWER_MASK);
            k[i] = k[i + M] ^ twist(y);
        }
        for i in N - M..N - 1 {
            let y = (k[i] & UPPER_MASK) | (k[i + 1] & LOWER_MASK);
            k[i] = k[i + M - N] ^ twist(y);
        }
        let y = (k[N - 1] & UPPER_MASK) | (k[0] & LOWER_MASK);
        k[N - 1] = k[M - 1] ^ twist(y);
        self.pos = 0;
    }
}

/// The smallest `2^m − 1 >= max`.
fn gen_mask(max: u64) -> u64 {
    let mut mask = max;
    mask |= mask >> 1;
    mask |= mask >> 2;
    mask |= mask >> 4;
    mask |= mask >> 8;
    mask |= mask >> 16;
    mask |= mask >> 32;
    mask
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reference_mt19937_output_for_default_seed() {
        // Matsumoto & Nishimura's reference: init_genrand(5489) starts 3499211612, 581869302.
        let mut rng = Mt19937::new(5489);
        assert_eq!(rng.next_u32(), 3_499_211_612);
        assert_eq!(rng.next_u32(), 581_869_302);
        // The 10000th output of the default-seeded generator (C++ std::mt19937 check value).
        let mut rng = Mt19937::new(5489);
        let v = (0..10_000).map(|_| rng.next_u32()).last();
        assert_eq!(v, Some(4_123_659_995));
    }

    #[test]
    fn empty_range_draws_nothing_and_invalid_range_is_refused() {
        let mut rng = Mt19937::new(3);
        assert_eq!(rng.randint(2, 3), Some(2));
        assert_eq!(rng.pos(), N);
        assert_eq!(rng.randint(0, 0), None);
        let mut out = [7i64; 4];
        assert!(!rng.randint_fill(5, 5, &mut out));
        assert_eq!(out, [7; 4]);
        assert_eq!(rng.pos(), N);
    }

    #[test]
    fn masked_rejection_consumes_one_word_per_attempt() {
        // randint(0, 3): mask 3; a word whose low two bits are 3 is rejected.
        let mut words = Mt19937::new(11);
        let mut rng = Mt19937::new(11);
        for _ in 0..200 {
            let expected = loop {
                let w = words.next_u32() & 3;
                if w <= 2 {
                    break i64::from(w);
                }
            };
            assert_eq!(rng.randint(0, 3), Some(expected));
            assert_eq!(rng.pos(), words.pos());
        }
    }

    #[test]
    fn random_sample_uses_two_words_in_unit_interval() {
        let mut rng = Mt19937::new(1);
        for i in 1..=100 {
            let x = rng.random_sample();
            assert!((0.0..1.0).contains(&x));
            assert_eq!(rng.pos(), 2 * i);
        }
    }
}
