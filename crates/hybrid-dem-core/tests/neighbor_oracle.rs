//! The cell list + Verlet list finds exactly the pairs that the O(N^2) search finds, on random
//! polydisperse configurations in walled, periodic and unbounded domains (property test). Exact
//! equality: both use the same distance expression, so there is no tolerance.

use hybrid_dem_core::domain::Domain;
use hybrid_dem_core::neighbor::{brute_force_pairs, NeighborList};
use proptest::prelude::*;

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]
    #[test]
    fn verlet_list_equals_brute_force(
        n in 2usize..160,
        seed in 0u64..1_000_000,
        periodic in proptest::array::uniform3(any::<bool>()),
        bounded in any::<bool>(),
        skin_rel in 0.0f64..0.5,
        spread in 0.0f64..1.0,
    ) {
        let mut state = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        let mut rand = move || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let r0 = 1e-3;
        let radii: Vec<f64> = (0..n).map(|_| r0 * (1.0 + spread * (rand() - 0.5))).collect();
        let skin = skin_rel * r0;
        let l = 30.0 * r0;
        let domain = if bounded {
            Domain::new(Some([l, 0.8 * l, 1.2 * l]), periodic).unwrap()
        } else {
            Domain::unbounded()
        };
        let lengths = domain.lengths.unwrap_or([l; 3]);
        let x: Vec<[f64; 3]> = (0..n).map(|_| [0, 1, 2].map(|k| rand() * lengths[k])).collect();
        let mut list = NeighborList::new(skin);
        list.build(&x, &radii, &domain, &domain.image_shifts(), false);
        let oracle = brute_force_pairs(&x, &radii, &domain, skin);
        prop_assert_eq!(list.pairs(), oracle.clone());
        // The partitioned list (hybrid): `upper(i)` holds exactly the pairs with j > i.
        let mut part = NeighborList::new(skin);
        part.build_with(&x, &radii, &domain, &domain.image_shifts(), false, false, true);
        let mut upper: Vec<(u32, u32, u8)> = (0..n)
            .flat_map(|i| part.upper(i).iter().map(move |e| (i as u32, e.j, e.image)))
            .collect();
        upper.sort_unstable();
        prop_assert_eq!(upper, oracle);
    }
}
