//! Tests of `nlbac::buffer::ReplayMemory`: push/gather, validation, sampling
//! without replacement, ring overwrite, and the safetensors side file.

use std::collections::BTreeSet;
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};

use candle_core::Tensor;
use nlbac::buffer::{Batch, ReplayMemory, Transition, TransitionDims};
use nlbac::checkpoint::CheckpointMeta;
use nlbac::rng::seeded;
use nlbac::NlbacError;

const DIMS: TransitionDims = TransitionDims { obs: 3, act: 2, lyapunov: 4 };

/// A transition whose every entry encodes `i` and its field/position.
fn tr(i: usize) -> Transition {
    let f = i as f32;
    Transition {
        obs: vec![f, f + 0.1, f + 0.2],
        action: vec![-f, -f - 0.5],
        reward: 10.0 * f,
        lyapunov_cost: 0.5 * f,
        barrier_signal: -0.25 * f,
        lyapunov_input: vec![f + 1.0, f + 2.0, f + 3.0, f + 4.0],
        next_lyapunov_input: vec![f + 5.0, f + 6.0, f + 7.0, f + 8.0],
        next_obs: vec![f + 0.01, f + 0.02, f + 0.03],
        mask: if i.is_multiple_of(2) { 1.0 } else { 0.0 },
        t: 0.1 * f,
        next_t: 0.1 * f + 0.1,
    }
}

fn rows(t: &Tensor) -> Vec<Vec<f32>> {
    t.to_vec2::<f32>().unwrap()
}

/// Row `r` of a batch, reassembled as a Transition.
fn row(b: &Batch, r: usize) -> Transition {
    let get = |t: &Tensor| rows(t)[r].clone();
    Transition {
        obs: get(&b.obs),
        action: get(&b.action),
        reward: get(&b.reward)[0],
        lyapunov_cost: get(&b.lyapunov_cost)[0],
        barrier_signal: get(&b.barrier_signal)[0],
        lyapunov_input: get(&b.lyapunov_input),
        next_lyapunov_input: get(&b.next_lyapunov_input),
        next_obs: get(&b.next_obs),
        mask: get(&b.mask)[0],
        t: get(&b.t)[0],
        next_t: get(&b.next_t)[0],
    }
}

fn assert_shapes(b: &Batch, n: usize) {
    assert_eq!(b.obs.dims(), &[n, 3]);
    assert_eq!(b.action.dims(), &[n, 2]);
    assert_eq!(b.reward.dims(), &[n, 1]);
    assert_eq!(b.lyapunov_cost.dims(), &[n, 1]);
    assert_eq!(b.barrier_signal.dims(), &[n, 1]);
    assert_eq!(b.lyapunov_input.dims(), &[n, 4]);
    assert_eq!(b.next_lyapunov_input.dims(), &[n, 4]);
    assert_eq!(b.next_obs.dims(), &[n, 3]);
    assert_eq!(b.mask.dims(), &[n, 1]);
    assert_eq!(b.t.dims(), &[n, 1]);
    assert_eq!(b.next_t.dims(), &[n, 1]);
    assert_eq!(b.obs.dtype(), candle_core::DType::F32);
}

static COUNTER: AtomicUsize = AtomicUsize::new(0);

/// A unique temp directory, removed on drop.
struct TempDir(PathBuf);

impl TempDir {
    fn new(tag: &str) -> Self {
        let n = COUNTER.fetch_add(1, Ordering::SeqCst);
        let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos();
        let p = std::env::temp_dir().join(format!("nlbac_buffer_test_{tag}_{}_{n}_{nanos}", std::process::id()));
        std::fs::create_dir_all(&p).unwrap();
        TempDir(p)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

#[test]
fn push_gather_round_trip() {
    let mut m = ReplayMemory::new(DIMS, 10);
    assert!(m.is_empty());
    assert_eq!(m.len(), 0);
    for i in 0..5 {
        m.push(&tr(i)).unwrap();
    }
    assert_eq!(m.len(), 5);
    assert!(!m.is_empty());
    let idx = [4usize, 0, 2, 2];
    let b = m.gather(&idx).unwrap();
    assert_shapes(&b, 4);
    for (r, &i) in idx.iter().enumerate() {
        assert_eq!(row(&b, r), tr(i), "row {r} (index {i})");
    }
    // Empty gather.
    let b = m.gather(&[]).unwrap();
    assert_eq!(b.obs.dims(), &[0, 3]);
    // Out of range.
    let msg = m.gather(&[1, 5]).unwrap_err().to_string();
    assert!(msg.contains('5'), "{msg}");
}

#[test]
fn dynamics_gather_holds_the_full_gathers_four_fields_at_every_width() {
    // Widths 1 to 7 cover the fixed-width copies (1-6) and the general one.
    for obs in 1..=7usize {
        let dims = TransitionDims { obs, act: obs % 3 + 1, lyapunov: 2 };
        let mut m = ReplayMemory::new(dims, 64);
        for i in 0..40 {
            let v = |w: usize, base: f32| (0..w).map(|j| base + i as f32 + 0.01 * j as f32).collect::<Vec<f32>>();
            let t = Transition {
                obs: v(obs, 0.5),
                action: v(dims.act, -3.0),
                reward: i as f32,
                lyapunov_cost: 0.0,
                barrier_signal: -(i as f32),
                lyapunov_input: v(2, 1.0),
                next_lyapunov_input: v(2, 2.0),
                next_obs: v(obs, 7.0),
                mask: 1.0,
                t: 0.1 * i as f32,
                next_t: 0.1 * (i + 1) as f32,
            };
            m.push(&t).unwrap();
        }
        let idx = [39usize, 0, 17, 17, 5];
        let (full, dynamics) = (m.gather(&idx).unwrap(), m.gather_dynamics(&idx).unwrap());
        for (name, a, b) in [
            ("obs", &full.obs, &dynamics.obs),
            ("action", &full.action, &dynamics.action),
            ("t", &full.t, &dynamics.t),
            ("next_obs", &full.next_obs, &dynamics.next_obs),
        ] {
            assert_eq!(a.dims(), b.dims(), "{name} at obs width {obs}");
            assert_eq!(a.flatten_all().unwrap().to_vec1::<f32>().unwrap(), b.flatten_all().unwrap().to_vec1::<f32>().unwrap(), "{name} at obs width {obs}");
        }
        let obs_rows = dynamics.obs.to_vec2::<f32>().unwrap();
        assert_eq!(obs_rows[2][obs - 1], 0.5 + 17.0 + 0.01 * (obs - 1) as f32, "row 17's last obs element");
        let msg = m.gather_dynamics(&[3, 40]).unwrap_err().to_string();
        assert!(msg.contains("40"), "{msg}");
    }
}

#[test]
fn wrong_width_is_rejected_without_side_effects() {
    let mut m = ReplayMemory::new(DIMS, 4);
    m.push(&tr(0)).unwrap();
    let cases: Vec<(&str, Transition)> = vec![
        ("obs", Transition { obs: vec![1.0; 2], ..tr(1) }),
        ("action", Transition { action: vec![1.0; 3], ..tr(1) }),
        ("lyapunov_input", Transition { lyapunov_input: vec![], ..tr(1) }),
        ("next_lyapunov_input", Transition { next_lyapunov_input: vec![0.0; 5], ..tr(1) }),
        ("next_obs", Transition { next_obs: vec![0.0; 4], ..tr(1) }),
    ];
    for (field, t) in cases {
        let err = m.push(&t).unwrap_err();
        assert!(matches!(err, NlbacError::Shape { .. }), "{field}: {err}");
        assert!(err.to_string().contains(field), "{field}: {err}");
        assert_eq!(m.len(), 1, "{field}: a rejected push changed the length");
    }
    // The memory still works and holds exactly the good rows.
    m.push(&tr(2)).unwrap();
    let b = m.gather(&[0, 1]).unwrap();
    assert_eq!(row(&b, 0), tr(0));
    assert_eq!(row(&b, 1), tr(2));
}

#[test]
fn non_finite_is_rejected() {
    let mut m = ReplayMemory::new(DIMS, 4);
    let cases = vec![
        Transition { reward: f32::NAN, ..tr(1) },
        Transition { obs: vec![0.0, f32::NAN, 0.0], ..tr(1) },
        Transition { next_obs: vec![0.0, 0.0, f32::INFINITY], ..tr(1) },
        Transition { mask: f32::NEG_INFINITY, ..tr(1) },
        Transition { next_t: f32::NAN, ..tr(1) },
        Transition { lyapunov_input: vec![0.0, 0.0, 0.0, f32::NAN], ..tr(1) },
    ];
    for t in cases {
        let err = m.push(&t).unwrap_err();
        assert!(matches!(err, NlbacError::NonFinite(_)), "{err}");
    }
    assert_eq!(m.len(), 0);
}

#[test]
fn sample_indices_without_replacement() {
    let mut m = ReplayMemory::new(DIMS, 100);
    for i in 0..50 {
        m.push(&tr(i)).unwrap();
    }
    let a = m.sample_indices(&mut seeded(7), 20).unwrap();
    let b = m.sample_indices(&mut seeded(7), 20).unwrap();
    let c = m.sample_indices(&mut seeded(8), 20).unwrap();
    assert_eq!(a, b, "same seed, different indices");
    assert_ne!(a, c, "different seeds, same indices");
    assert_eq!(a.len(), 20);
    let set: BTreeSet<usize> = a.iter().copied().collect();
    assert_eq!(set.len(), 20, "indices repeat: {a:?}");
    assert!(a.iter().all(|&i| i < 50));

    // Successive draws from one generator differ.
    let mut rng = seeded(7);
    let d1 = m.sample_indices(&mut rng, 20).unwrap();
    let d2 = m.sample_indices(&mut rng, 20).unwrap();
    assert_eq!(d1, a);
    assert_ne!(d1, d2);

    // k == len gives a permutation; k > len errors; k == 0 is empty.
    let all = m.sample_indices(&mut seeded(1), 50).unwrap();
    let set: BTreeSet<usize> = all.iter().copied().collect();
    assert_eq!(set, (0..50).collect());
    assert!(m.sample_indices(&mut seeded(1), 51).is_err());
    assert!(m.sample_indices(&mut seeded(1), 0).unwrap().is_empty());
    assert!(ReplayMemory::new(DIMS, 5).sample_indices(&mut seeded(1), 1).is_err());

    // Every row is reachable and sampling is roughly uniform.
    let mut counts = vec![0usize; 50];
    let mut rng = seeded(99);
    for _ in 0..400 {
        for i in m.sample_indices(&mut rng, 5).unwrap() {
            counts[i] += 1;
        }
    }
    // expected 40 per row
    assert!(counts.iter().all(|&c| (15..=70).contains(&c)), "{counts:?}");
}

#[test]
fn ring_overwrites_oldest_when_full() {
    let mut m = ReplayMemory::new(DIMS, 3);
    for i in 0..5 {
        m.push(&tr(i)).unwrap();
        assert_eq!(m.len(), (i + 1).min(3));
    }
    // rows: slot 0 <- 3, slot 1 <- 4, slot 2 still 2
    let b = m.gather(&[0, 1, 2]).unwrap();
    assert_eq!(row(&b, 0), tr(3));
    assert_eq!(row(&b, 1), tr(4));
    assert_eq!(row(&b, 2), tr(2));
    assert!(m.gather(&[3]).is_err());
    // Two more: slot 2 <- 5, slot 0 <- 6.
    m.push(&tr(5)).unwrap();
    m.push(&tr(6)).unwrap();
    let b = m.gather(&[0, 1, 2]).unwrap();
    let rewards: Vec<f32> = (0..3).map(|r| row(&b, r).reward).collect();
    assert_eq!(rewards, vec![60.0, 40.0, 50.0]);
    assert_eq!(row(&b, 0), tr(6));
    assert_eq!(m.len(), 3);

    // Capacity 1.
    let mut one = ReplayMemory::new(DIMS, 1);
    one.push(&tr(1)).unwrap();
    one.push(&tr(2)).unwrap();
    assert_eq!(one.len(), 1);
    assert_eq!(row(&one.gather(&[0]).unwrap(), 0), tr(2));
}

#[test]
fn save_load_round_trips_exactly() {
    let dir = TempDir::new("roundtrip");
    let path = dir.0.join("memory.safetensors");
    let mut m = ReplayMemory::new(DIMS, 4);
    for i in 0..6 {
        // awkward values to test bit-exactness
        let mut t = tr(i);
        t.reward = 1.0 / 3.0 + i as f32 * 1e-7;
        t.obs[0] = f32::MIN_POSITIVE * (i + 1) as f32;
        t.action[1] = -0.0;
        m.push(&t).unwrap();
    }
    let meta = CheckpointMeta::new("nlbac", "car_following", 3);
    m.save(&path, &meta).unwrap();
    assert!(path.is_file());
    let l = ReplayMemory::load(&path, DIMS, 4).unwrap();
    assert_eq!(l.len(), m.len());
    let idx: Vec<usize> = (0..4).collect();
    let (a, b) = (m.gather(&idx).unwrap(), l.gather(&idx).unwrap());
    let bits = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    for (x, y) in [
        (&a.obs, &b.obs),
        (&a.action, &b.action),
        (&a.reward, &b.reward),
        (&a.lyapunov_cost, &b.lyapunov_cost),
        (&a.barrier_signal, &b.barrier_signal),
        (&a.lyapunov_input, &b.lyapunov_input),
        (&a.next_lyapunov_input, &b.next_lyapunov_input),
        (&a.next_obs, &b.next_obs),
        (&a.mask, &b.mask),
        (&a.t, &b.t),
        (&a.next_t, &b.next_t),
    ] {
        assert_eq!(bits(x), bits(y));
    }
    // The ring position is restored: the next push overwrites the same slot.
    let mut m2 = m;
    let mut l2 = l;
    m2.push(&tr(100)).unwrap();
    l2.push(&tr(100)).unwrap();
    let (a, b) = (m2.gather(&idx).unwrap(), l2.gather(&idx).unwrap());
    assert_eq!(bits(&a.obs), bits(&b.obs));
    assert_eq!(row(&b, 2), tr(100), "6 pushes into 4 slots put the 7th at slot 2");
    // Same sampling from the same seed.
    assert_eq!(m2.sample_indices(&mut seeded(5), 3).unwrap(), l2.sample_indices(&mut seeded(5), 3).unwrap());

    // Partially filled memory, and an empty one.
    let mut p = ReplayMemory::new(DIMS, 10);
    p.push(&tr(1)).unwrap();
    p.push(&tr(2)).unwrap();
    let path2 = dir.0.join("partial.safetensors");
    p.save(&path2, &meta).unwrap();
    let mut lp = ReplayMemory::load(&path2, DIMS, 10).unwrap();
    assert_eq!(lp.len(), 2);
    lp.push(&tr(3)).unwrap();
    let b = lp.gather(&[0, 1, 2]).unwrap();
    assert_eq!((row(&b, 0), row(&b, 1), row(&b, 2)), (tr(1), tr(2), tr(3)));

    let e = ReplayMemory::new(DIMS, 10);
    let path3 = dir.0.join("empty.safetensors");
    e.save(&path3, &meta).unwrap();
    let le = ReplayMemory::load(&path3, DIMS, 10).unwrap();
    assert!(le.is_empty());
}

/// A side file written before the `barrier_signal` column existed (every
/// run directory of hand-written-constraint runs made before it) loads, with
/// that column zero and every other column unchanged; a file lacking any
/// other column is refused.
#[test]
fn side_files_without_the_barrier_signal_load_with_zeros() {
    let dir = TempDir::new("old_layout");
    let (new, old) = (dir.0.join("new.safetensors"), dir.0.join("old.safetensors"));
    let mut m = ReplayMemory::new(DIMS, 4);
    for i in 0..3 {
        m.push(&tr(i + 1)).unwrap();
    }
    m.save(&new, &CheckpointMeta::new("nlbac", "car_following", 0)).unwrap();
    let ck = nlbac::checkpoint::load(&new).unwrap();
    let without =
        |dropped: &str| -> Vec<(String, Tensor)> { ck.names().filter(|n| *n != dropped).map(|n| (n.to_string(), ck.get(n).unwrap().clone())).collect() };
    nlbac::checkpoint::save(&old, &ck.meta, &without("memory.barrier_signal")).unwrap();
    let l = ReplayMemory::load(&old, DIMS, 4).unwrap();
    for r in 0..3 {
        let got = row(&l.gather(&[r]).unwrap(), 0);
        assert_eq!(got, Transition { barrier_signal: 0.0, ..tr(r + 1) }, "row {r}");
    }
    nlbac::checkpoint::save(&old, &ck.meta, &without("memory.mask")).unwrap();
    let msg = ReplayMemory::load(&old, DIMS, 4).err().expect("a file without masks loaded").to_string();
    assert!(msg.contains("memory.mask"), "{msg}");
}

#[test]
fn load_rejects_other_widths_and_missing_files() {
    let dir = TempDir::new("widths");
    let path = dir.0.join("m.safetensors");
    let mut m = ReplayMemory::new(DIMS, 4);
    m.push(&tr(0)).unwrap();
    m.save(&path, &CheckpointMeta::new("nlbac", "car_following", 0)).unwrap();
    let other = TransitionDims { obs: 4, ..DIMS };
    let msg = ReplayMemory::load(&path, other, 4).err().expect("other widths accepted").to_string();
    assert!(msg.contains("memory.obs"), "{msg}");
    assert!(ReplayMemory::load(&path, TransitionDims { lyapunov: 2, ..DIMS }, 4).is_err());
    assert!(ReplayMemory::load(&dir.0.join("absent.safetensors"), DIMS, 4).is_err());
    // Saving into a missing directory fails.
    assert!(m.save(&dir.0.join("no/such/dir/m.safetensors"), &CheckpointMeta::new("a", "b", 0)).is_err());
}

#[test]
fn load_rejects_capacity_smaller_than_stored_length() {
    let dir = TempDir::new("capacity");
    let path = dir.0.join("m.safetensors");
    let mut m = ReplayMemory::new(DIMS, 4);
    for i in 0..4 {
        m.push(&tr(i)).unwrap();
    }
    m.save(&path, &CheckpointMeta::new("nlbac", "car_following", 0)).unwrap();
    assert!(ReplayMemory::load(&path, DIMS, 2).is_err(), "a capacity-2 memory accepted 4 rows");
}

#[test]
fn capacity_zero_push_does_not_panic() {
    let r = std::panic::catch_unwind(|| {
        let mut m = ReplayMemory::new(DIMS, 0);
        let _ = m.push(&tr(0));
        m.len()
    });
    assert!(r.is_ok(), "push on a capacity-0 memory panicked");
    assert_eq!(r.unwrap(), 0);
}

#[test]
fn load_into_another_capacity_is_refused() {
    // A memory restores its ring exactly, so it only loads into the capacity it
    // was saved with (a resumed run uses the same config); anything else would
    // reorder evictions.
    let dir = TempDir::new("grow");
    let path = dir.0.join("m.safetensors");
    let mut m = ReplayMemory::new(DIMS, 3);
    for i in 0..4 {
        m.push(&tr(i)).unwrap(); // holds 1, 2, 3
    }
    m.save(&path, &CheckpointMeta::new("nlbac", "car_following", 0)).unwrap();
    let msg = ReplayMemory::load(&path, DIMS, 5).err().expect("other capacity accepted").to_string();
    assert!(msg.contains("capacity 3") && msg.contains("capacity 5"), "{msg}");
    let l = ReplayMemory::load(&path, DIMS, 3).unwrap();
    assert_eq!(l.len(), 3);
}

/// Step `k` of an episode `e` of a chain: `obs = [e, k, 0]`, times `k`, `k + 1`.
fn chain_step(e: usize, k: usize) -> Transition {
    Transition {
        obs: vec![e as f32, k as f32, 0.0],
        action: vec![k as f32, 0.0],
        reward: 0.0,
        lyapunov_cost: 0.0,
        barrier_signal: 0.0,
        lyapunov_input: vec![0.0; 4],
        next_lyapunov_input: vec![0.0; 4],
        next_obs: vec![e as f32, (k + 1) as f32, 0.0],
        mask: 1.0,
        t: k as f32,
        next_t: (k + 1) as f32,
    }
}

/// Windows of `h` steps never cross an episode boundary or the ring's write
/// position, and `gather_windows` hands out step `j` of each window in batch `j`.
#[test]
fn windows_stay_inside_one_episode_and_the_ring_order() {
    let mut m = ReplayMemory::new(DIMS, 100);
    for e in 0..2 {
        for k in 0..5 {
            m.push(&chain_step(e, k)).unwrap();
        }
    }
    assert_eq!(m.window_starts(1), (0..10).collect::<Vec<_>>());
    assert_eq!(m.window_starts(3), vec![0, 1, 2, 5, 6, 7]);
    assert_eq!(m.window_starts(5), vec![0, 5]);
    assert!(m.window_starts(6).is_empty());
    let w = m.gather_windows(&[1, 6], 3).unwrap();
    assert_eq!(w.len(), 3);
    for (j, b) in w.iter().enumerate() {
        assert_eq!(rows(&b.obs), vec![vec![0.0, (1 + j) as f32, 0.0], vec![1.0, (1 + j) as f32, 0.0]]);
    }
    let err = m.gather_windows(&[3], 3).unwrap_err().to_string();
    assert!(err.contains("row 3"), "{err}");
    // A full ring: the newest row (position - 1) is not continued by the oldest.
    let mut ring = ReplayMemory::new(DIMS, 4);
    for k in 0..6 {
        ring.push(&chain_step(0, k)).unwrap();
    }
    // Rows hold steps [4, 5, 2, 3]; position = 2.
    assert_eq!(ring.window_starts(2), vec![0, 2]);
}
