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

/// A box of edges `l` times `aspect` [m], each axis walled or periodic, or unbounded space, and
/// `n` positions uniform in it (in the box's extent when unbounded).
fn random_box(
    rand: &mut impl FnMut() -> f64,
    n: usize,
    l: f64,
    aspect: [f64; 3],
    bounded: bool,
    periodic: [bool; 3],
) -> (Domain, Vec<[f64; 3]>) {
    let domain = if bounded {
        Domain::new(Some(aspect.map(|a| a * l)), periodic).unwrap()
    } else {
        Domain::unbounded()
    };
    let lengths = domain.lengths.unwrap_or([l; 3]);
    let x = (0..n)
        .map(|_| [0, 1, 2].map(|k| rand() * lengths[k]))
        .collect();
    (domain, x)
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
        let (domain, x) = random_box(&mut rand, n, 30.0 * r0, [1.0, 0.8, 1.2], bounded, periodic);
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
        // A half list (the soft scheme's) holds the same found entries, in the same order,
        // and nothing else.
        let mut half = NeighborList::new(skin);
        half.half = true;
        half.build_with(&x, &radii, &domain, &domain.image_shifts(), false, false);
        for i in 0..n {
            prop_assert_eq!(half.of(i), part.upper(i));
            prop_assert_eq!(half.upper(i), part.upper(i));
        }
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
        let build = |threads: usize, half: bool| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| {
                let mut list = NeighborList::new(skin);
                list.half = half;
                list.build(&x, &radii, &domain, &domain.image_shifts(), false);
                list
            })
        };
        let one = build(1, false);
        prop_assert_eq!(one.pairs(), brute_force_pairs(&x, &radii, &domain, skin));
        // Half lists (the soft scheme's) too: their rows are the full rows' found entries.
        let one_half = build(1, true);
        for i in 0..n {
            prop_assert_eq!(one_half.of(i), one.upper(i));
        }
        for threads in [2, 3, 5] {
            for (half, one) in [(false, &one), (true, &one_half)] {
                let other = build(threads, half);
                prop_assert_eq!(&other.start, &one.start);
                prop_assert_eq!(&other.upper_end, &one.upper_end);
                prop_assert_eq!(&other.entries, &one.entries);
            }
        }
    }
}

/// The displacements of `n` particles since a build: each at most `slow` [m] long, but those of
/// `fast` particles (some may be drawn twice) `far` / 2 to `far` [m], in random directions.
fn displacements(
    rand: &mut impl FnMut() -> f64,
    n: usize,
    fast: usize,
    slow: f64,
    far: f64,
) -> Vec<[f64; 3]> {
    let mut d: Vec<[f64; 3]> = (0..n)
        .map(|_| {
            let v = [0, 1, 2].map(|_| rand() - 0.5);
            let len = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(1e-12);
            let s = slow * rand() / len;
            v.map(|c| c * s)
        })
        .collect();
    for _ in 0..fast.min(n) {
        let i = ((rand() * n as f64) as usize).min(n - 1);
        let v = [0, 1, 2].map(|_| rand() - 0.5);
        let len = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(1e-12);
        let s = far * (0.5 + 0.5 * rand()) / len;
        d[i] = v.map(|c| c * s);
    }
    d
}

/// `n` spheres of radii 0.75 to 1.25 mm at random in a box (see `random_box`) dense enough for
/// near pairs and long enough for one image of each within the cut-off (`dilute` > 1: in some
/// cases dilute enough for cells that are not all neighbours), and their list of skin
/// `skin_rel` mm, built there: radii [m], domain, positions [m], list and skin [m].
fn listed_box(
    rand: &mut impl FnMut() -> f64,
    n: usize,
    periodic: [bool; 3],
    bounded: bool,
    skin_rel: f64,
    dilute: f64,
) -> (Vec<f64>, Domain, Vec<[f64; 3]>, NeighborList, f64) {
    let r0 = 1e-3;
    let radii: Vec<f64> = (0..n).map(|_| r0 * (0.75 + 0.5 * rand())).collect();
    let skin = skin_rel * r0;
    let l = dilute * (2.0 * r0 * (n as f64 / 0.3).cbrt()).max(12.0 * r0);
    let (domain, x) = random_box(rand, n, l, [1.0, 0.9, 1.1], bounded, periodic);
    let mut list = NeighborList::new(skin);
    list.build(&x, &radii, &domain, &domain.image_shifts(), false);
    (radii, domain, x, list, skin)
}

/// The sum of the two largest lengths of `d` [m], as the list check of every step takes it.
fn two_largest(d: &[[f64; 3]]) -> f64 {
    let mut len: Vec<f64> = d
        .iter()
        .map(|v| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt())
        .collect();
    len.sort_unstable_by(|a, b| b.total_cmp(a));
    len.iter().take(2).sum()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]
    /// The finer list check (`NeighborList::holds_near`, pair by pair among near particles,
    /// which spares the hybrid a rebuild when the two largest displacements belong to particles
    /// far apart) never passes a list that misses a pair whose gap can now be below `need`
    /// (whatever the directions of the displacements, which it does not see); its margin
    /// bounds the displacement sum of every pair within reach of another; and it passes
    /// whenever the two largest displacements alone show that the list holds. Most particles
    /// move a little, a few (the fast ones) up to a skin; the list is from the positions before.
    /// (About one case in six passes where the two largest displacements ask for a rebuild.)
    #[test]
    fn near_check_never_passes_a_list_that_misses_a_pair(
        n in 2usize..600,
        seed in 0u64..1_000_000,
        periodic in proptest::array::uniform3(any::<bool>()),
        bounded in any::<bool>(),
        skin_rel in 0.05f64..0.5,
        need_rel in 0.0f64..0.4,
        slow_rel in 0.0f64..0.3,
        fast in 0usize..8,
        far_rel in 0.2f64..1.0,
        dilute in 1.0f64..4.0,
    ) {
        let mut rand = uniform(seed);
        let (radii, domain, x, list, skin) =
            listed_box(&mut rand, n, periodic, bounded, skin_rel, dilute);
        let d = displacements(&mut rand, n, fast, slow_rel * skin, far_rel * skin);
        let y: Vec<[f64; 3]> = x.iter().zip(&d).map(|(p, v)| [0, 1, 2].map(|k| p[k] + v[k])).collect();
        let reach = two_largest(&d);
        let need = need_rel * skin;
        let got = list.holds_near(&y, &domain, reach, need);
        if reach + need <= skin {
            prop_assert!(got.is_some(), "the two largest displacements show that the list holds");
        }
        if let Some(slack) = got {
            prop_assert!(slack >= 0.0);
            // Only the lengths of the displacements count, so the worst case of each pair is
            // the one where the two moved straight at each other: every pair outside the list
            // (a gap of at least the skin at the build) must still be `need` apart then.
            let len = |v: &[f64; 3]| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            let shifts = domain.image_shifts();
            let gap = |i: u32, j: u32, image: u8| {
                let s = shifts[image as usize];
                let (a, b) = (x[i as usize], x[j as usize]);
                len(&[0, 1, 2].map(|k| b[k] + s[k] - a[k])) - radii[i as usize] - radii[j as usize]
            };
            let kept: std::collections::BTreeSet<(u32, u32, u8)> = list.pairs().into_iter().collect();
            for (i, j, image) in brute_force_pairs(&x, &radii, &domain, skin + reach + need) {
                let moved = len(&d[i as usize]) + len(&d[j as usize]);
                if !kept.contains(&(i, j, image)) {
                    prop_assert!(
                        gap(i, j, image) - moved >= need - 1e-12 * skin,
                        "pair ({}, {}) outside the list can close to {} (need = {})",
                        i, j, gap(i, j, image) - moved, need
                    );
                }
                // The margin bounds the sum of every pair near enough to be checked.
                if gap(i, j, image) < reach + need {
                    prop_assert!(
                        moved <= (skin - need - slack) * (1.0 + 1e-12),
                        "pair ({}, {}) moved {} together, beyond the margin", i, j, moved
                    );
                }
            }
        }
    }
}

/// The finer check spares a rebuild that the two largest displacements ask for when their two
/// particles are far apart, and asks for it when the same two are neighbours.
#[test]
fn near_check_tells_distant_from_neighbouring_fast_particles() {
    let r0 = 1e-3;
    let (side, spacing) = (10, 2.5 * r0);
    let domain = Domain::new(Some([side as f64 * spacing; 3]), [true; 3]).unwrap();
    let x: Vec<[f64; 3]> = (0..side * side * side)
        .map(|k| {
            [k % side, (k / side) % side, k / (side * side)].map(|c| (c as f64 + 0.5) * spacing)
        })
        .collect();
    let n = x.len();
    let radii = vec![r0; n];
    let skin = 0.2 * r0;
    let mut list = NeighborList::new(skin);
    list.build(&x, &radii, &domain, &domain.image_shifts(), false);
    // Two particles moved by 0.45 skin each, towards their neighbours in x; need = 0.2 skin:
    // 0.9 + 0.2 > 1, so the two largest displacements ask for a rebuild.
    let moved = |a: usize, b: usize| {
        let mut y = x.clone();
        y[a][0] += 0.45 * skin;
        y[b][0] += 0.45 * skin;
        y
    };
    let (reach, need) = (0.9 * skin, 0.2 * skin);
    // Opposite corners of the box (4.5 spacings apart through the periodic faces at least).
    let far = moved(0, n / 2 + side / 2 + side * side / 2);
    let slack = list.holds_near(&far, &domain, reach, need);
    // Its margin: 0.8 skin less 0.45 skin, and the others did not move.
    assert!(slack.is_some_and(|s| (s - 0.35 * skin).abs() <= 1e-9 * skin));
    // Neighbours in x, in the same cell and through the periodic faces: their sum is 0.9 skin.
    for other in [1, side - 1] {
        let near = moved(0, other);
        assert_eq!(list.holds_near(&near, &domain, reach, need), None);
    }
}

/// From 16 384 particles on the list search tests every run's candidates one by one, below in
/// straight-line groups with masked lanes (`neighbor::STRAIGHT_MAX_PARTICLES`): both sides of
/// the switch find exactly the O(N^2) pairs, in a walled and in a periodic box of polydisperse
/// spheres at about the paper's density.
#[test]
fn both_list_searches_equal_brute_force() {
    // (About 5 s each in release: the O(N^2) search.)
    for (n, periodic, seed) in [(16_383, false, 5), (16_384, true, 6)] {
        let mut rand = uniform(seed);
        let r0 = 1e-3;
        let radii: Vec<f64> = (0..n).map(|_| r0 * (0.8 + 0.4 * rand())).collect();
        // phi about 0.4: n (4/3 pi r0^3) / l^3.
        let l = (n as f64 * 4.19 * r0.powi(3) / 0.4).cbrt();
        let (domain, x) = random_box(&mut rand, n, l, [1.0, 1.0, 1.0], true, [periodic; 3]);
        let skin = 0.4 * r0;
        let mut list = NeighborList::new(skin);
        list.build(&x, &radii, &domain, &domain.image_shifts(), false);
        let oracle = brute_force_pairs(&x, &radii, &domain, skin);
        assert!(oracle.len() > n, "{} pairs at n = {n}", oracle.len());
        assert_eq!(list.pairs(), oracle, "n = {n}, periodic = {periodic}");
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]
    /// The exact list check (`NeighborList::holds_exact`, each particle at risk tested at the
    /// present positions) never passes a list that misses a pair whose gap is now below
    /// `need`, nor one after a particle has moved by more than skin - need; it does not apply
    /// to periodic domains. Most particles move less than half of skin - need (not at risk); a
    /// few pairs (the fast ones: a particle and its nearest particle outside the list) move
    /// straight at each other, each by 0.5 to 1.05 times skin - need, the worst directions.
    #[test]
    fn exact_check_never_passes_a_list_that_misses_a_pair(
        n in 2usize..600,
        seed in 0u64..1_000_000,
        periodic in proptest::array::uniform3(any::<bool>()),
        bounded in any::<bool>(),
        skin_rel in 0.05f64..0.5,
        need_rel in 0.0f64..0.4,
        slow_rel in 0.0f64..0.5,
        fast in 1usize..8,
        far_rel in 0.5f64..1.05,
        dilute in 1.0f64..2.0,
        floor_rel in 0.0f64..0.999,
        piece in 1usize..200,
    ) {
        let mut rand = uniform(seed);
        let (radii, domain, x, mut list, skin) =
            listed_box(&mut rand, n, periodic, bounded, skin_rel, dilute);
        let need = need_rel * skin;
        let budget = skin - need;
        let mut d = displacements(&mut rand, n, 0, slow_rel * budget, 0.0);
        let kept: std::collections::BTreeSet<(u32, u32, u8)> = list.pairs().into_iter().collect();
        let len = |v: &[f64; 3]| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        for _ in 0..fast.min(n) {
            let i = ((rand() * n as f64) as usize).min(n - 1);
            let listed = |j: usize| {
                let (a, b) = (i.min(j) as u32, i.max(j) as u32);
                kept.iter().any(|&(p, q, _)| (p, q) == (a, b))
            };
            let nearest = (0..n)
                .filter(|&j| j != i && !listed(j))
                .map(|j| ([0, 1, 2].map(|k| x[j][k] - x[i][k]), j))
                .min_by(|a, b| len(&a.0).total_cmp(&len(&b.0)));
            if let Some((v, j)) = nearest {
                let s = budget / len(&v).max(1e-300);
                d[i] = v.map(|c| c * s * far_rel);
                let other = 0.5 + 0.5 * rand();
                d[j] = v.map(|c| -c * s * other);
            }
        }
        let y: Vec<[f64; 3]> = x.iter().zip(&d).map(|(p, v)| [0, 1, 2].map(|k| p[k] + v[k])).collect();
        let got = list.holds_exact(&y, &radii, &domain, need, None);
        // The same answer from a list of the particles that moved far, as the hybrid's
        // end-of-step scan gives it: every particle from a threshold below the check's (at
        // most half of skin - need), in pieces, and the largest squared displacement.
        let d2: Vec<f64> = y
            .iter()
            .zip(&list.reference)
            .map(|(p, r)| [0, 1, 2].map(|k| p[k] - r[k]))
            .map(|v| v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
            .collect();
        let floor2 = floor_rel * 0.25 * budget * budget;
        let far: Vec<u32> = (0..n as u32).filter(|&i| d2[i as usize] >= floor2).collect();
        let pieces: Vec<Vec<u32>> = far.chunks(piece).map(|c| c.to_vec()).collect();
        let largest2 = d2.iter().cloned().fold(0.0, f64::max);
        let hinted = list.holds_exact(&y, &radii, &domain, need, Some((&pieces, largest2)));
        prop_assert_eq!(hinted, got);
        if domain.periodic.iter().any(|&p| p) {
            prop_assert_eq!(got, None);
            return Ok(());
        }
        if got == Some(true) {
            prop_assert!(d.iter().all(|v| len(v) <= skin - need), "a particle moved beyond skin - need");
            for pair in brute_force_pairs(&y, &radii, &domain, need) {
                prop_assert!(kept.contains(&pair), "pair {:?} within need is not in the list", pair);
            }
        }
    }
}

/// The exact check keeps a list that the bounds of the finer check give up: two neighbours
/// that moved 0.45 skin each in the same direction (their sum 0.9 skin, with need 0.2 skin,
/// above the skin); it gives the list up when the two move 0.7 skin each towards each other
/// (their gap, outside the list, then below need), and when one particle alone moves by more
/// than skin - need.
#[test]
fn exact_check_tells_parallel_from_converging_neighbours() {
    let r0 = 1e-3;
    let (side, spacing) = (10, 2.0 * r0 + 0.3 * r0);
    let domain = Domain::new(Some([side as f64 * spacing; 3]), [false; 3]).unwrap();
    let x: Vec<[f64; 3]> = (0..side * side * side)
        .map(|k| {
            [k % side, (k / side) % side, k / (side * side)].map(|c| (c as f64 + 0.5) * spacing)
        })
        .collect();
    let n = x.len();
    let radii = vec![r0; n];
    // Gaps of 0.3 r0 between lattice neighbours: outside a list of skin 0.2 r0.
    let skin = 0.2 * r0;
    let mut list = NeighborList::new(skin);
    list.build(&x, &radii, &domain, &domain.image_shifts(), false);
    assert!(list.pairs().is_empty());
    let need = 0.2 * skin;
    let (a, b) = (
        side * side * 5 + side * 5 + 4,
        side * side * 5 + side * 5 + 5,
    );
    let mut y = x.clone();
    y[a][1] += 0.45 * skin;
    y[b][1] += 0.45 * skin;
    assert_eq!(list.holds_near(&y, &domain, 0.9 * skin, need), None);
    assert_eq!(
        list.holds_exact(&y, &radii, &domain, need, None),
        Some(true)
    );
    // Towards each other: the gap 1.5 skin - 1.4 skin < need.
    let mut z = x.clone();
    z[a][0] += 0.7 * skin;
    z[b][0] -= 0.7 * skin;
    assert_eq!(
        list.holds_exact(&z, &radii, &domain, need, None),
        Some(false)
    );
    // One particle 0.85 skin sideways (no gap below need: 1.5 skin - 0.85 skin), beyond the
    // 0.8 skin that the wall candidates and the cells' reach allow.
    let mut w = x.clone();
    w[a][1] += 0.85 * skin;
    assert_eq!(
        list.holds_exact(&w, &radii, &domain, need, None),
        Some(false)
    );
    w[a][1] -= 0.1 * skin;
    assert_eq!(
        list.holds_exact(&w, &radii, &domain, need, None),
        Some(true)
    );
    // After a re-sort of the storage (here: a cyclic shift, which no symmetry of the lattice
    // undoes), the check names the particles by their new places: the converging pair is
    // still seen (the build's cells named them by the old).
    let perm: Vec<u32> = (0..n).map(|k| ((k + 337) % n) as u32).collect();
    let mut inv = vec![0u32; n];
    for (k, &old) in perm.iter().enumerate() {
        inv[old as usize] = k as u32;
    }
    list.permute(&perm, &inv);
    let moved: Vec<[f64; 3]> = perm.iter().map(|&k| z[k as usize]).collect();
    assert_eq!(
        list.holds_exact(&moved, &radii, &domain, need, None),
        Some(false)
    );
    let rest: Vec<[f64; 3]> = perm.iter().map(|&k| y[k as usize]).collect();
    assert_eq!(
        list.holds_exact(&rest, &radii, &domain, need, None),
        Some(true)
    );
}
