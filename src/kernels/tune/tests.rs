use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use super::*;
use crate::kernels::plan::{Dots, Form, Im2col, Product, Tiling};
use crate::kernels::reference::{shape, test_machine};

/// `test_machine` named `cpu`.
fn machine(cpu: &str) -> Machine {
    Machine {
        cpu: cpu.into(),
        ..test_machine()
    }
}

/// An entry of `cpu`'s, chosen among the candidates this build offers its shape.
fn entry(cpu: &str, threads: usize, pass: Pass, g: Geometry, plan: Plan) -> Entry {
    Entry {
        cpu: cpu.into(),
        threads,
        pass,
        shape: g,
        streams: 1,
        plan,
        micros: 10,
        default_micros: 20,
        candidates: digest(&candidates(pass, &g, &machine(cpu), threads, 1)),
    }
}

const WINOGRAD: Plan = Plan::Winograd(Tiling {
    form: Form::F4x4,
    tiles: 64,
    channels: 8,
    product: Product::Gemm,
});

#[test]
fn a_missing_cache_is_empty_and_quiet() {
    let dir = tempfile::tempdir().unwrap();
    let (plans, warnings) = load(&dir.path().join("none.json"), &machine("cpu"), 2);
    assert!(plans.is_empty() && warnings.is_empty());
}

#[test]
fn stored_plans_load_for_their_machine_only() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sub/conv-plans.json");
    let g = shape(4);
    store(&path, &entry("A", 2, Pass::Forward, g, WINOGRAD)).unwrap();
    store(&path, &entry("B", 2, Pass::Forward, g, WINOGRAD)).unwrap();
    let cuts = Plan::Im2col(Im2col {
        columns: 100,
        block_rows: 40,
        out_blocks: 2,
    });
    // A second store for the same key replaces the first.
    store(&path, &entry("A", 2, Pass::Forward, g, cuts)).unwrap();
    store(&path, &entry("A", 2, Pass::InputGrad, g, WINOGRAD)).unwrap();
    // The same shape timed beside another stream is a plan of its own.
    let beside = Entry {
        streams: 2,
        ..entry("A", 2, Pass::Forward, g, WINOGRAD)
    };
    store(&path, &beside).unwrap();
    let (plans, warnings) = load(&path, &machine("A"), 2);
    assert!(warnings.is_empty(), "{warnings:?}");
    assert_eq!(plans.len(), 3);
    assert_eq!(plans[&(Pass::Forward, g, 1)], cuts);
    assert_eq!(plans[&(Pass::InputGrad, g, 1)], WINOGRAD);
    assert_eq!(plans[&(Pass::Forward, g, 2)], WINOGRAD);
    assert_eq!(load(&path, &machine("B"), 2).0.len(), 1);
}

/// Writers storing at once each keep their entries: without the lock, one writer's rename
/// drops what another added since it read the file (and two threads of one process share
/// a temporary name).
#[test]
fn writers_storing_at_once_lose_no_entry() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("conv-plans.json");
    let (writers, each) = (4, 12);
    std::thread::scope(|s| {
        for w in 0..writers {
            let path = &path;
            s.spawn(move || {
                for i in 0..each {
                    let g = shape(1 + w * each + i);
                    store(path, &entry("cpu", 2, Pass::Forward, g, WINOGRAD)).unwrap();
                }
            });
        }
    });
    let (plans, warnings) = load(&path, &machine("cpu"), 2);
    assert!(warnings.is_empty(), "{warnings:?}");
    assert_eq!(plans.len(), writers * each);
}

/// A plan is kept with the digest of the candidates it won among: one chosen among others (an
/// rcfusion with another kernel or cut) or among none named is timed again.
#[test]
fn a_plan_chosen_among_other_candidates_is_timed_again() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("conv-plans.json");
    let g = shape(4);
    store(&path, &entry("cpu", 2, Pass::Forward, g, WINOGRAD)).unwrap();
    let other = Entry {
        candidates: "0123456789abcdef".into(),
        ..entry("cpu", 2, Pass::InputGrad, g, WINOGRAD)
    };
    let unnamed = Entry {
        candidates: String::new(),
        ..entry("cpu", 2, Pass::WeightGrad, g, WINOGRAD)
    };
    store(&path, &other).unwrap();
    store(&path, &unnamed).unwrap();
    let (plans, warnings) = load(&path, &machine("cpu"), 2);
    assert_eq!(plans.len(), 1, "{plans:?}");
    assert!(plans.contains_key(&(Pass::Forward, g, 1)));
    assert_eq!(warnings.len(), 1, "{warnings:?}");
    assert!(
        warnings[0].contains("2 plan(s) chosen among other candidates"),
        "{warnings:?}"
    );
    // Another candidate list has another digest; the same list, the same.
    let offered = |g: &Geometry| digest(&candidates(Pass::Forward, g, &test_machine(), 2, 1));
    assert_eq!(offered(&shape(1)), offered(&shape(1)));
    assert_ne!(offered(&shape(1)), offered(&shape(32)));
}

#[test]
fn a_cache_from_another_cpu_or_thread_count_warns_and_gives_no_plans() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("conv-plans.json");
    store(
        &path,
        &entry("Other CPU", 2, Pass::Forward, shape(4), WINOGRAD),
    )
    .unwrap();
    for (cpu, threads) in [("This CPU", 2), ("Other CPU", 8)] {
        let (plans, warnings) = load(&path, &machine(cpu), threads);
        assert!(plans.is_empty());
        assert_eq!(warnings.len(), 1, "{warnings:?}");
        assert!(
            warnings[0].contains("tuned on Other CPU with 2 threads"),
            "{warnings:?}"
        );
        assert!(warnings[0].contains("default plans"), "{warnings:?}");
    }
}

#[test]
fn a_corrupt_or_stale_cache_warns_and_gives_no_plans() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("conv-plans.json");
    let stale = serde_json::json!({"format": FORMAT + 1, "entries": []}).to_string();
    let stale_says = format!("in format {} of another rcfusion version", FORMAT + 1);
    for (bytes, says) in [
        (
            &b"{\"format\": 1, \"entries\": [{\"cpu\": "[..],
            "is not a plan cache",
        ),
        (&b"\xff\xfe garbage"[..], "is not a plan cache"),
        (&b"[1, 2, 3]"[..], "is not a plan cache"),
        (stale.as_bytes(), &stale_says[..]),
    ] {
        std::fs::write(&path, bytes).unwrap();
        let (plans, warnings) = load(&path, &machine("cpu"), 2);
        assert!(plans.is_empty());
        assert_eq!(warnings.len(), 1, "{warnings:?}");
        assert!(warnings[0].contains(says), "{warnings:?}");
        assert!(warnings[0].contains(&path.display().to_string()));
    }
    // Storing over a corrupt file starts it afresh.
    std::fs::write(&path, b"not json").unwrap();
    store(&path, &entry("cpu", 2, Pass::Forward, shape(4), WINOGRAD)).unwrap();
    let (plans, warnings) = load(&path, &machine("cpu"), 2);
    assert!(warnings.is_empty() && plans.len() == 1);
}

#[test]
fn plans_that_do_not_fit_their_shape_are_dropped_with_a_warning() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("conv-plans.json");
    let strided = Geometry {
        stride: [2, 2],
        ..shape(4)
    };
    let zero = Plan::Im2col(Im2col {
        columns: 0,
        block_rows: 8,
        out_blocks: 1,
    });
    store(&path, &entry("cpu", 2, Pass::Forward, strided, WINOGRAD)).unwrap();
    // Dot products compute the forward pass only.
    let dots = Plan::Dots(Dots { rows: 4 });
    store(&path, &entry("cpu", 2, Pass::WeightGrad, shape(4), dots)).unwrap();
    store(&path, &entry("cpu", 2, Pass::InputGrad, shape(4), zero)).unwrap();
    // Products along output channels are a forward plan only.
    let along = |pass| {
        let tiling = Tiling {
            form: Form::F4x4,
            tiles: 16,
            channels: shape(2).channels,
            product: Product::AlongChannels,
        };
        entry("cpu", 2, pass, shape(2), Plan::Winograd(tiling))
    };
    store(&path, &along(Pass::InputGrad)).unwrap();
    store(&path, &along(Pass::Forward)).unwrap();
    store(&path, &entry("cpu", 2, Pass::Forward, shape(4), WINOGRAD)).unwrap();
    let (plans, warnings) = load(&path, &machine("cpu"), 2);
    assert_eq!(plans.len(), 2);
    assert_eq!(warnings.len(), 1, "{warnings:?}");
    assert!(
        warnings[0].contains("4 plan(s) that do not fit"),
        "{warnings:?}"
    );
}

/// `plan`'s place among `plans`, and how many times it has run, this run counted.
fn tally_run(plans: &[Plan], runs: &Mutex<Vec<usize>>, plan: Plan) -> (usize, usize) {
    let i = plans.iter().position(|&p| p == plan).expect("a candidate");
    let mut runs = runs.lock().unwrap();
    runs[i] += 1;
    (i, runs[i])
}

#[test]
fn the_closest_candidates_are_timed_again_and_the_fastest_of_them_wins() {
    // The second candidate is the fastest, but its first run is slow; the third's first
    // run is its fastest. One timing each would keep the third.
    let machine = test_machine();
    let g = Geometry::square(1, 16, 28, 16, [3, 1, 1]);
    let plans = candidates(Pass::Forward, &g, &machine, threads(), 1);
    assert!(plans.len() >= 3, "{plans:?}");
    let runs = Mutex::new(vec![0usize; plans.len()]);
    let run = |plan: Plan| {
        let (i, n) = tally_run(&plans, &runs, plan);
        // Margins of 10 ms and more, as a sleep on a busy machine runs over: the second
        // is within 30% of the third's first run, the others far outside it.
        let ms = match (i, n) {
            (1, 1) => 42,
            (1, _) => 20,
            (2, 1) => 40,
            (2, _) => 60,
            _ => 100,
        };
        std::thread::sleep(Duration::from_millis(ms));
        vec![i as f32]
    };
    let (entry, output) = time_candidates(Pass::Forward, &g, &machine, 1, None, run);
    assert_eq!(entry.plan, plans[1]);
    assert_eq!(output, [1.0], "the output is the winner's");
    assert!(entry.micros < 40_000, "{}", entry.micros);
    assert!(entry.default_micros >= 100_000, "{}", entry.default_micros);
    // The distant candidates ran once (twice, those that pack their weight); the two
    // close ones and the default three times.
    let runs = runs.into_inner().unwrap();
    assert_eq!(&runs[..3], [3, 3, 3]);
    let once = |i: usize| 1 + usize::from(plans[i].reads_packed_weight());
    assert!((3..plans.len()).all(|i| runs[i] == once(i)), "{runs:?}");
}

#[test]
fn a_plan_the_cache_held_stays_unless_clearly_beaten() {
    // The third candidate is held, and timed again though far from the fastest first
    // timing: a second within 10% of it leaves it, one twice as fast takes its place.
    let machine = test_machine();
    let g = Geometry::square(1, 16, 28, 16, [3, 1, 1]);
    let plans = candidates(Pass::Forward, &g, &machine, threads(), 1);
    assert!(plans.len() >= 3, "{plans:?}");
    for (held_first_ms, challenger_ms, winner) in [(80, 39, 2), (40, 20, 1)] {
        let runs = Mutex::new(vec![0usize; plans.len()]);
        let run = |plan: Plan| {
            let (i, n) = tally_run(&plans, &runs, plan);
            let ms = match (i, n) {
                (1, _) => challenger_ms,
                (2, 1) => held_first_ms,
                (2, _) => 40,
                _ => 100,
            };
            std::thread::sleep(Duration::from_millis(ms));
            vec![i as f32]
        };
        let (entry, output) = time_candidates(Pass::Forward, &g, &machine, 1, Some(plans[2]), run);
        assert_eq!(entry.plan, plans[winner], "{challenger_ms} ms");
        assert_eq!(output, [winner as f32], "the output is the winner's");
        let runs = runs.into_inner().unwrap();
        assert!(runs[2] >= 3, "the held plan is timed again: {runs:?}");
    }
}

#[test]
fn a_plan_that_packs_its_weight_is_timed_after_its_packing_run() {
    // Every plan that reads the weight packed is the fastest once it is packed, but its
    // first run packs it and is the slowest of all; timed on it, none would be timed again.
    let machine = test_machine();
    let g = Geometry::square(1, 16, 28, 16, [3, 2, 1]);
    let plans = candidates(Pass::Forward, &g, &machine, threads(), 1);
    assert!(plans.iter().any(Plan::reads_packed_weight), "{plans:?}");
    let runs = Mutex::new(vec![0usize; plans.len()]);
    let run = |plan: Plan| {
        let (i, n) = tally_run(&plans, &runs, plan);
        let ms = match (plan.reads_packed_weight(), n) {
            (true, 1) => 120,
            (true, _) => 10,
            (false, _) => 40,
        };
        std::thread::sleep(Duration::from_millis(ms));
        vec![i as f32]
    };
    let (entry, _) = time_candidates(Pass::Forward, &g, &machine, 1, None, run);
    assert!(entry.plan.reads_packed_weight(), "{}", entry.plan);
    assert!(entry.micros < 40_000, "{}", entry.micros);
}

#[test]
fn the_environment_names_the_policy() {
    assert_eq!(Policy::from_env(None), Ok(Policy::On));
    assert_eq!(Policy::from_env(Some("off")), Ok(Policy::Off));
    assert_eq!(
        Policy::from_env(Some(" winograd ")),
        Ok(Policy::Winograd(Form::F4x4))
    );
    assert_eq!(
        Policy::from_env(Some("winograd-4x4")),
        Ok(Policy::Winograd(Form::F4x4))
    );
    assert_eq!(
        Policy::from_env(Some("winograd-2x2")),
        Ok(Policy::Winograd(Form::F2x2))
    );
    assert!(
        Policy::from_env(Some("fast"))
            .unwrap_err()
            .contains("\"fast\"")
    );
}

#[test]
fn a_profile_counts_the_calls_it_ran_on_every_thread_and_only_those() {
    let (alone, beside_it) = (
        Geometry::square(1, 4, 6, 5, [3, 1, 1]),
        Geometry::square(1, 5, 6, 4, [1, 1, 0]),
    );
    let run = |g: &Geometry| {
        choose(Pass::Forward, g, |_| {
            std::thread::sleep(Duration::from_millis(2));
            vec![1.0]
        })
    };
    // Not profiled: not counted.
    run(&alone);
    let (output, Profile { calls, stream_ends }) = profiled(|| {
        with_policy(Policy::Off, || {
            run(&alone);
            run(&alone);
            // A stream on another of the pool's threads, as an inference pass runs one.
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(2)
                .build()
                .unwrap();
            let streams = (beside(|| run(&alone)), beside(|| run(&beside_it)));
            pool.install(|| rayon::join(streams.0, streams.1))
        })
    });
    assert_eq!(output, (vec![1.0], vec![1.0]));
    run(&alone);
    let default = |g: &Geometry| Plan::default_for(Pass::Forward, g, Machine::current());
    let of = |g: &Geometry, streams: usize| {
        calls
            .iter()
            .find(|c| c.shape == *g && c.streams == streams)
            .unwrap_or_else(|| panic!("{g:?} in {streams} streams is missing from {calls:?}"))
    };
    assert_eq!(calls.len(), 3, "{calls:?}");
    for (g, streams, count) in [(alone, 1, 2), (alone, 2, 1), (beside_it, 2, 1)] {
        let c = of(&g, streams);
        assert_eq!(
            (c.pass, c.plan, c.calls),
            (Pass::Forward, default(&g), count)
        );
        assert!(c.micros >= 2_000 * count, "{c:?}");
    }
    assert!(
        calls.windows(2).all(|w| w[0].micros >= w[1].micros),
        "the longest first: {calls:?}"
    );
    assert!(stream_ends.is_empty(), "no pass reported its streams");
}

#[test]
fn profiles_at_once_and_within_one_another_each_keep_their_own() {
    let (outer_shape, inner_shape, other_shape) = (
        Geometry::square(1, 3, 5, 2, [1, 1, 0]),
        Geometry::square(1, 2, 5, 3, [1, 1, 0]),
        Geometry::square(1, 2, 3, 3, [1, 1, 0]),
    );
    let run = |g: &Geometry| with_policy(Policy::Off, || choose(Pass::Forward, g, |_| vec![]));
    let shapes = |profile: &Profile| -> Vec<(Geometry, u64)> {
        profile.calls.iter().map(|c| (c.shape, c.calls)).collect()
    };
    let ((inner, other), outer) = profiled(|| {
        run(&outer_shape);
        // Another thread's profile, running while this one does.
        let other = std::thread::scope(|s| {
            s.spawn(|| {
                profiled(|| {
                    run(&other_shape);
                    streams_ended([Duration::from_millis(3), Duration::from_millis(4)]);
                })
                .1
            })
            .join()
            .unwrap()
        });
        let ((), inner) = profiled(|| {
            run(&inner_shape);
            run(&inner_shape);
        });
        streams_ended([Duration::from_millis(1), Duration::from_millis(2)]);
        run(&outer_shape);
        (inner, other)
    });
    assert_eq!(shapes(&outer), [(outer_shape, 2)]);
    assert_eq!(
        outer.stream_ends,
        [[Duration::from_millis(1), Duration::from_millis(2)]]
    );
    assert_eq!(shapes(&inner), [(inner_shape, 2)]);
    assert!(inner.stream_ends.is_empty());
    assert_eq!(shapes(&other), [(other_shape, 1)]);
    assert_eq!(
        other.stream_ends,
        [[Duration::from_millis(3), Duration::from_millis(4)]]
    );
    // Outside every profile, nothing is kept, for the next profile or any other.
    streams_ended([Duration::ZERO; 2]);
    run(&outer_shape);
    let ((), next) = profiled(|| ());
    assert!(
        next.calls.is_empty() && next.stream_ends.is_empty(),
        "{next:?}"
    );
}

/// Held by the tests that time: the process's policy stays off, so the flag that one
/// thread is timing is theirs alone, one at a time.
static TIMING_TESTS: Mutex<()> = Mutex::new(());

fn timing_test() -> std::sync::MutexGuard<'static, ()> {
    TIMING_TESTS
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
}

#[test]
fn a_candidate_that_panics_leaves_later_shapes_to_be_timed() {
    let _alone = timing_test();
    with_policy(Policy::Retune, || {
        let failed = Geometry::square(1, 5, 9, 7, [3, 1, 1]);
        let panicked = std::panic::catch_unwind(|| {
            choose(Pass::Forward, &failed, |_| panic!("a candidate failed"))
        });
        assert!(panicked.is_err());
        let runs = AtomicUsize::new(0);
        choose(Pass::Forward, &shape(3), |_| {
            runs.fetch_add(1, Ordering::Relaxed);
            Vec::new()
        });
        assert!(runs.into_inner() > 1, "the next shape ran once, untimed");
    });
}

/// A run of 4 ms that counts how many runs are under way at once, and the most so far.
fn counted_run(running: &AtomicUsize, most: &AtomicUsize) -> Vec<f32> {
    let now = running.fetch_add(1, Ordering::SeqCst) + 1;
    most.fetch_max(now, Ordering::SeqCst);
    std::thread::sleep(Duration::from_millis(4));
    running.fetch_sub(1, Ordering::SeqCst);
    Vec::new()
}

#[test]
fn a_shape_met_while_another_thread_times_it_runs_at_once_untimed() {
    let _alone = timing_test();
    let g = Geometry::square(1, 7, 11, 5, [3, 1, 1]);
    let (running, most) = (AtomicUsize::new(0), AtomicUsize::new(0));
    // Each call's own time: the timer's spans every candidate's runs, the other's one run.
    let meet = || {
        let start = std::time::Instant::now();
        choose(Pass::Forward, &g, |_| counted_run(&running, &most));
        start.elapsed()
    };
    // Three threads: two for the timer's candidate and its copy, one for the other stream.
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(3)
        .build()
        .unwrap();
    let (a, b) =
        pool.install(|| with_policy(Policy::Retune, || rayon::join(beside(meet), beside(meet))));
    let (quick, timer) = if a < b { (a, b) } else { (b, a) };
    assert!(
        quick * 4 < timer,
        "the other stream waited for the timing: {quick:?} against {timer:?}"
    );
    let timed = tuned().iter().filter(|e| e.shape == g).count();
    assert_eq!(timed, 1);
}

#[test]
fn a_convolution_met_inside_a_timing_runs_without_waiting_for_it() {
    let _alone = timing_test();
    let (outer, inner) = (
        Geometry::square(1, 9, 7, 3, [3, 1, 1]),
        Geometry::square(1, 3, 7, 9, [3, 1, 1]),
    );
    // Each candidate of the outer shape meets the inner one while its own timing is
    // under way, as a thread does that takes up another stream's work while it waits on
    // a timed run: waiting there for the timing to end would wait forever.
    let (done, finished) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        with_policy(Policy::Retune, || {
            choose(Pass::Forward, &outer, |_| {
                choose(Pass::Forward, &inner, |_| Vec::new());
                Vec::new()
            })
        });
        done.send(()).unwrap();
    });
    let ended = finished.recv_timeout(Duration::from_secs(30));
    assert!(
        ended.is_ok(),
        "the inner convolution waited on the timing around it"
    );
    assert!(tuned().iter().any(|e| e.shape == outer));
}

#[test]
fn a_shape_met_beside_another_stream_is_timed_beside_a_copy_of_itself() {
    let _alone = timing_test();
    let g = Geometry::square(1, 6, 10, 6, [3, 1, 1]);
    // The most runs of a candidate at once while `g` is met beside another stream or
    // alone (each run long enough for the pool's other thread to take up a copy).
    let most_at_once = |is_beside: bool| {
        let (running, most) = (AtomicUsize::new(0), AtomicUsize::new(0));
        let meet = || choose(Pass::Forward, &g, |_| counted_run(&running, &most));
        if is_beside {
            beside(meet)()
        } else {
            meet()
        };
        most.into_inner()
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap();
    pool.install(|| {
        with_policy(Policy::Retune, || {
            assert_eq!(most_at_once(false), 1);
            assert_eq!(most_at_once(true), 2);
        })
    });
    let timed: Vec<usize> = tuned()
        .iter()
        .filter(|e| e.shape == g)
        .map(|e| e.streams)
        .collect();
    assert_eq!(timed, [1, 2]);
}

#[test]
fn a_thread_override_picks_winograd_where_it_applies() {
    let g = shape(2);
    let seen = |policy| {
        let picked = Mutex::new(Vec::new());
        with_policy(policy, || {
            choose(Pass::Forward, &g, |plan| {
                picked.lock().unwrap().push(plan);
                Vec::new()
            })
        });
        picked.into_inner().unwrap()
    };
    for form in Form::ALL {
        let winograd = seen(Policy::Winograd(form));
        assert!(
            matches!(winograd[..], [Plan::Winograd(t)] if t.form == form),
            "{winograd:?}"
        );
    }
    let off = seen(Policy::Off);
    assert_eq!(
        off,
        [Plan::default_for(Pass::Forward, &g, Machine::current())]
    );
}
