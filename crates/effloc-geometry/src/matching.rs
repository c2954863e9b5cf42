//! Pairing a query's descriptors with one mapped frame's: the nearest by Hamming
//! distance, kept when it is clearly nearer than the second (Lowe's ratio test) and
//! close enough, and each map point given to one query keypoint at most (the
//! nearest), so a repeated texture cannot pile many keypoints on one point.

/// Hamming distance of two 256-bit descriptors.
#[inline(always)]
pub fn hamming(a: &[u8; 32], b: &[u8; 32]) -> u32 {
    let (x, y) = (words(a), words(b));
    (0..4).map(|i| (x[i] ^ y[i]).count_ones()).sum()
}

/// When a query descriptor's nearest map descriptor is its match.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MatchParams {
    /// Best distance must be below ratio x the second best.
    pub ratio: f32,
    /// Largest Hamming distance of a match (of 256 bits).
    pub max_distance: u32,
}

impl Default for MatchParams {
    fn default() -> Self {
        MatchParams { ratio: 0.8, max_distance: 64 }
    }
}

/// (query index, map index) pairs between `query` and one frame's `map` descriptors.
pub fn match_descriptors(query: &[[u8; 32]], map: &[[u8; 32]], params: &MatchParams) -> Vec<(usize, usize)> {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("popcnt") {
        // SAFETY: the CPU has the instruction this copy is compiled to use.
        return unsafe { match_with_popcnt(query, map, params) };
    }
    match_generic(query, map, params)
}

/// The same loop compiled with the POPCNT instruction (x86-64's baseline has none, and
/// a software bit count is ~3 x slower: matching is most of the refinement's time).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "popcnt")]
unsafe fn match_with_popcnt(query: &[[u8; 32]], map: &[[u8; 32]], params: &MatchParams) -> Vec<(usize, usize)> {
    match_generic(query, map, params)
}

/// Query descriptors compared with each map descriptor in one sweep: eight independent
/// nearest-two searches keep the core busy where one waits on its own comparisons (on
/// the shipped room's frames 0.68-0.77 x the time of one at a time, the pairs identical).
const QUERIES_PER_SWEEP: usize = 8;

/// A descriptor as four 64-bit words.
#[inline(always)]
fn words(d: &[u8; 32]) -> [u64; 4] {
    std::array::from_fn(|i| u64::from_le_bytes(d[8 * i..8 * i + 8].try_into().expect("8 bytes")))
}

#[inline(always)]
fn match_generic(query: &[[u8; 32]], map: &[[u8; 32]], params: &MatchParams) -> Vec<(usize, usize)> {
    let map_words: Vec<[u64; 4]> = map.iter().map(words).collect();
    // For each map descriptor, the query keypoint that claimed it and at what distance.
    let mut claimed: Vec<Option<(u32, usize)>> = vec![None; map.len()];
    for (sweep, queries) in query.chunks(QUERIES_PER_SWEEP).enumerate() {
        let mut q = [[0u64; 4]; QUERIES_PER_SWEEP];
        for (k, d) in queries.iter().enumerate() {
            q[k] = words(d);
        }
        let mut best = [u32::MAX; QUERIES_PER_SWEEP];
        let mut second = [u32::MAX; QUERIES_PER_SWEEP];
        let mut best_j = [usize::MAX; QUERIES_PER_SWEEP];
        for (j, m) in map_words.iter().enumerate() {
            // All eight lanes (a short last sweep's spare ones are never read).
            for k in 0..QUERIES_PER_SWEEP {
                let d = (q[k][0] ^ m[0]).count_ones()
                    + (q[k][1] ^ m[1]).count_ones()
                    + (q[k][2] ^ m[2]).count_ones()
                    + (q[k][3] ^ m[3]).count_ones();
                if d < best[k] {
                    second[k] = best[k];
                    best[k] = d;
                    best_j[k] = j;
                } else if d < second[k] {
                    second[k] = d;
                }
            }
        }
        for k in 0..queries.len() {
            let (best, second, best_j, qi) = (best[k], second[k], best_j[k], sweep * QUERIES_PER_SWEEP + k);
            if best_j == usize::MAX || best > params.max_distance || (best as f32) >= params.ratio * second as f32 {
                continue;
            }
            match claimed[best_j] {
                Some((d, _)) if d <= best => {}
                _ => claimed[best_j] = Some((best, qi)),
            }
        }
    }
    let mut pairs: Vec<(usize, usize)> =
        claimed.iter().enumerate().filter_map(|(j, c)| c.map(|(_, qi)| (qi, j))).collect();
    pairs.sort_unstable();
    pairs
}

#[cfg(test)]
mod tests {
    use super::*;

    fn descriptor(seed: u64) -> [u8; 32] {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(1);
        std::array::from_fn(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            s as u8
        })
    }

    fn flip(mut d: [u8; 32], bits: usize) -> [u8; 32] {
        for b in 0..bits {
            d[b / 8 % 32] ^= 1 << (b % 8);
        }
        d
    }

    #[test]
    fn hamming_counts_differing_bits() {
        let a = descriptor(1);
        assert_eq!(hamming(&a, &a), 0);
        assert_eq!(hamming(&a, &flip(a, 10)), 10);
        assert_eq!(hamming(&[0; 32], &[255; 32]), 256);
    }

    #[test]
    fn near_copies_match_and_strangers_do_not() {
        let map: Vec<[u8; 32]> = (0..50).map(descriptor).collect();
        let query = vec![flip(map[7], 5), flip(map[30], 12), descriptor(999)];
        assert_eq!(match_descriptors(&query, &map, &MatchParams::default()), vec![(0, 7), (1, 30)]);
    }

    #[test]
    fn an_ambiguous_match_fails_the_ratio_test() {
        let a = descriptor(3);
        // Two map descriptors equally near the query: no clear winner.
        let map = vec![flip(a, 4), flip(a, 4).map(|b| b.rotate_left(0)), descriptor(4)];
        let query = vec![a];
        assert!(match_descriptors(&query, &map, &MatchParams::default()).is_empty());
    }

    /// One query at a time, every distance sorted: what the sweeps must equal.
    fn reference(query: &[[u8; 32]], map: &[[u8; 32]], params: &MatchParams) -> Vec<(usize, usize)> {
        let mut claimed: Vec<Option<(u32, usize)>> = vec![None; map.len()];
        for (qi, q) in query.iter().enumerate() {
            let mut distances: Vec<(u32, usize)> = map.iter().enumerate().map(|(j, m)| (hamming(q, m), j)).collect();
            distances.sort();
            let (best, best_j) = distances.first().copied().unwrap_or((u32::MAX, usize::MAX));
            let second = distances.get(1).map_or(u32::MAX, |d| d.0);
            if best_j == usize::MAX || best > params.max_distance || (best as f32) >= params.ratio * second as f32 {
                continue;
            }
            match claimed[best_j] {
                Some((d, _)) if d <= best => {}
                _ => claimed[best_j] = Some((best, qi)),
            }
        }
        let mut pairs: Vec<_> = claimed.iter().enumerate().filter_map(|(j, c)| c.map(|(_, qi)| (qi, j))).collect();
        pairs.sort_unstable();
        pairs
    }

    #[test]
    fn sweeps_of_queries_match_as_one_query_at_a_time() {
        // Map descriptors in families of near copies, queries near some of them (ties,
        // ambiguous pairs, strangers), in counts that leave a short last sweep.
        let map: Vec<[u8; 32]> =
            (0..403).map(|i| flip(descriptor(i / 4), (i as usize % 4) * 30 + i as usize % 7)).collect();
        let query: Vec<[u8; 32]> =
            (0..301).map(|i| flip(descriptor(i / 3 + 50 * (i % 2)), (i as usize * 13) % 100)).collect();
        for params in [MatchParams::default(), MatchParams { ratio: 0.9, max_distance: 80 }] {
            let found = match_descriptors(&query, &map, &params);
            assert_eq!(found, reference(&query, &map, &params), "{params:?}");
            assert!(found.len() > 50, "the case exercises matches: {}", found.len());
        }
        for n in [0, 1, 7, 8, 9] {
            assert_eq!(
                match_descriptors(&query[..n], &map, &MatchParams::default()),
                reference(&query[..n], &map, &MatchParams::default())
            );
        }
        assert!(match_descriptors(&query, &[], &MatchParams::default()).is_empty());
    }

    #[test]
    fn one_map_point_goes_to_its_nearest_query_keypoint_only() {
        let m = descriptor(5);
        let map = vec![m, descriptor(6)];
        let query = vec![flip(m, 9), flip(m, 3)];
        assert_eq!(match_descriptors(&query, &map, &MatchParams::default()), vec![(1, 0)]);
    }
}
