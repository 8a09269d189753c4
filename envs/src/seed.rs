//! Seeds of independent random streams.

/// A seed for stream `index` derived from `seed` (SplitMix64 finaliser), so that streams of
/// nearby seeds are unrelated. Every process of a run derives the same streams from the
/// run seed: a task visit's environments, each actor's environments and sampling.
pub fn derive_seed(seed: u64, index: u64) -> u64 {
    let mut z = seed
        .wrapping_add(0x9e37_79b9_7f4a_7c15)
        .wrapping_add(index.wrapping_mul(0xbf58_476d_1ce4_e5b9));
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}
