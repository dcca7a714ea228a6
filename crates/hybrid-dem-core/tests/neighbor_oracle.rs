//! The cell list + Verlet list finds exactly the pairs that the O(N^2) search finds, on random
//! polydisperse configurations in walled, periodic and unbounded domains (property test). Exact
//! equality: both use the same distance expression, so there is no tolerance (a pair across a
//! periodic boundary found from the higher index adds the image shift to the other particle, which
//! could round differently only for a pair within an ulp of the cut-off, never met by chance).

use hybrid_dem_core::domain::Domain;
use hybrid_dem_core::neighbor::{brute_force_pairs, NeighborList};
use proptest::prelude::*;

/// A stream of uniform numbers in [0, 1) from `seed` (a 64-bit LCG's top 53 bits).
fn uniform(seed: u64) -> impl FnMut() -> f64 {
    let mut state = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    move || {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (state >> 11) as f64 / (1u64 << 53) as f64
    }
}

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
        let mut rand = uniform(seed);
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
        // The found halves (the hybrid's `upper`): every pair exactly once, from either side
        // (from j's side the image is the inverse one, code 26 - c), and the full list is
        // symmetric: j lists i with the inverse image whenever i lists j.
        let mut part = NeighborList::new(skin);
        part.build_with(&x, &radii, &domain, &domain.image_shifts(), false, false);
        let mut upper: Vec<(u32, u32, u8)> = (0..n)
            .flat_map(|i| {
                part.upper(i).iter().map(move |e| {
                    let i = i as u32;
                    if i < e.j { (i, e.j, e.image) } else { (e.j, i, 26 - e.image) }
                })
            })
            .collect();
        upper.sort_unstable();
        for i in 0..n {
            for e in part.of(i) {
                let back = part.of(e.j as usize).iter().filter(|b| b.j as usize == i && b.image == 26 - e.image);
                prop_assert_eq!(back.count(), 1);
            }
        }
        prop_assert_eq!(upper, oracle);
        // A list keeps its stencil across builds while the grid's shape stays: a rebuild of
        // the same list on a contracted configuration (another shape, or the same) is exact too.
        let y: Vec<[f64; 3]> = x.iter().map(|p| p.map(|c| 0.7 * c)).collect();
        list.build(&y, &radii, &domain, &domain.image_shifts(), false);
        prop_assert_eq!(list.pairs(), brute_force_pairs(&y, &radii, &domain, skin));
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(12))]
    /// Lists of several chunks (`par::CHUNK` particles each) are assembled in one piece of rows
    /// per thread, the finds that cross pieces going through outboxes: 1, 2, 3 and 5 threads
    /// must give the same arrays (every row's transposes in the order of their finders), and
    /// the pairs of the O(N^2) search. The storage is in random order (no spatial sort), so
    /// many finds cross pieces.
    #[test]
    fn list_arrays_do_not_depend_on_the_thread_count(
        n in 300usize..2500,
        seed in 0u64..1_000_000,
        periodic in proptest::array::uniform3(any::<bool>()),
    ) {
        let mut rand = uniform(seed);
        let r0 = 1e-3;
        let radii: Vec<f64> = (0..n).map(|_| r0 * (0.8 + 0.4 * rand())).collect();
        let l = 2.0 * r0 * (n as f64 / 0.3).cbrt();
        let domain = Domain::new(Some([l, l, l]), periodic).unwrap();
        let x: Vec<[f64; 3]> = (0..n).map(|_| [0, 1, 2].map(|_| rand() * l)).collect();
        let skin = 0.2 * r0;
        let build = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| {
                let mut list = NeighborList::new(skin);
                list.build(&x, &radii, &domain, &domain.image_shifts(), false);
                list
            })
        };
        let one = build(1);
        prop_assert_eq!(one.pairs(), brute_force_pairs(&x, &radii, &domain, skin));
        for threads in [2, 3, 5] {
            let other = build(threads);
            prop_assert_eq!(&other.start, &one.start);
            prop_assert_eq!(&other.upper_end, &one.upper_end);
            prop_assert_eq!(&other.entries, &one.entries);
        }
    }
}
