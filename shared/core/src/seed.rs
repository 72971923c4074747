//! Seeds for random draws. Every draw is seeded by what it is for (the run seed, the
//! step, the robot, a salt per use), never by call order, so the reference engine and
//! a distributed run draw the same numbers whatever runs when.

/// The SplitMix64 finaliser: a bijection of `u64` that spreads every input bit over
/// the output, so nearby inputs (consecutive steps or robots) give unrelated seeds.
pub fn splitmix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_finaliser_matches_splitmix64s_reference_output() {
        // SplitMix64 from state 0: the first output is the finaliser of the golden
        // gamma 0x9E3779B97F4A7C15.
        assert_eq!(splitmix64(0x9E37_79B9_7F4A_7C15), 0xE220_A839_7B1D_CDAF);
    }
}
