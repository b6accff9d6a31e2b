//! The closure check's costs: `cargo bench -p placedb-verify --bench closures`.
//!
//! On the simulated 3-robot world (`loop_sim`: laps of a shared loop, drift 0.002 rad +
//! 0.02 m per 2 m step, closure noise 0.01 rad / 0.05 m): one pairwise test, one new
//! closure into a group of 1 000 (p50 / p99 of the graph's `add` plus a decision), and
//! the whole 90 %-outlier case from nothing. Issue 24's targets: ≤ 1 µs, ≤ 5 ms p99,
//! ≤ 2 s. Prints figures with precision and recall; asserts nothing.

use placedb_verify::alignment::{self, Near};
use placedb_verify::decide::{decide, State};
use placedb_verify::loop_sim::{true_drift, world};
use placedb_verify::loops::{Config, Graph};
use placedb_verify::pcm;
use std::hint::black_box;
use std::time::Instant;

fn main() {
    let mut w = world(3, 250, 1);
    w.true_closures(400, 1);
    w.outliers(0.9, 2);
    let inputs = w.inputs(true_drift(), 1);
    let truth = w.truth_of(1);

    // One pairwise test.
    let (a, b) = (inputs[0].c, inputs[1].c);
    let n = 200_000;
    let t0 = Instant::now();
    for _ in 0..n {
        black_box(pcm::distance2(black_box(&a), black_box(&b), 1.0));
    }
    println!("pairwise test: {:.3} µs", t0.elapsed().as_secs_f64() * 1e6 / n as f64);

    // The whole 90 % case, one closure at a time, then one decision.
    let t0 = Instant::now();
    let mut g = Graph::new(Config::default());
    for i in &inputs {
        g.add(*i);
    }
    g.refresh();
    let d = decide(&g);
    let whole = t0.elapsed().as_secs_f64();
    debug(&g, &d, &truth);
    let accepted: Vec<u64> = d.states.iter().filter(|(_, s)| s.0 == State::Accepted).map(|(&id, _)| id).collect();
    let good = accepted.iter().filter(|&&id| truth[id as usize - 1]).count();
    let trues = truth.iter().filter(|&&t| t).count();
    println!(
        "90 % outliers: {} closures ({} true) in {:.2} s; precision {:.4}, recall {:.4}",
        inputs.len(),
        trues,
        whole,
        good as f64 / accepted.len().max(1) as f64,
        good as f64 / trues as f64
    );

    // A near-place alignment: the pose graph over every accepted closure, for robot 1's
    // last place, against the weighted average it replaced.
    let tracks = w.tracks(true_drift());
    let (idx, kf) = w.keyframes.iter().enumerate().rfind(|(_, k)| k.traj == 1).unwrap();
    let near = Near { along: kf.along, pose: kf.odom };
    let true_pose = w.frames[0].inverse().compose(&kf.truth);
    for (name, solve) in [("pose graph", true), ("weighted average", false)] {
        let t0 = Instant::now();
        let a = if solve {
            alignment::align_near(&g, &d, 1, 0, near, idx as u64, &tracks)
        } else {
            alignment::align(&g, &d, 1, 0, Some(near))
        };
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        let e = true_pose.between(&a.frames.t.compose(&kf.odom));
        let off = e.t.iter().map(|x| x * x).sum::<f64>().sqrt();
        println!(
            "near_place alignment by {name}: {ms:.2} ms, {:.2}° and {off:.2} m off at robot 1's last place",
            e.angle().to_degrees()
        );
    }

    // One more closure into the largest group, which holds about 1 000.
    let (key, size) = g.groups.iter().map(|(k, gr)| (*k, gr.members.len())).max_by_key(|&(_, n)| n).unwrap();
    let extra: Vec<_> =
        inputs.iter().filter(|i| (i.from_traj.min(i.to_traj), i.from_traj.max(i.to_traj)) == key).take(101).collect();
    let mut times = Vec::new();
    let mut parts = Vec::new();
    for (k, i) in extra.iter().enumerate() {
        let mut c = **i;
        c.id = 1_000_000 + k as u64;
        let mut g2 = g.clone();
        let t0 = Instant::now();
        g2.add(c);
        let t1 = Instant::now();
        g2.refresh();
        let t2 = Instant::now();
        black_box(decide(&g2));
        times.push(t0.elapsed().as_secs_f64() * 1e3);
        parts.push([(t1 - t0).as_secs_f64() * 1e3, (t2 - t1).as_secs_f64() * 1e3, t2.elapsed().as_secs_f64() * 1e3]);
    }
    times.sort_by(f64::total_cmp);
    for j in 0..3 {
        let mut v: Vec<f64> = parts.iter().map(|p: &[f64; 3]| p[j]).collect();
        v.sort_by(f64::total_cmp);
        println!("  part {j}: p50 {:.2} ms, p99 {:.2} ms", v[v.len() / 2], v[v.len() * 99 / 100]);
    }
    println!(
        "one closure into a group of {size}: p50 {:.2} ms, p99 {:.2} ms (add, refresh, decide every pair)",
        times[times.len() / 2],
        times[times.len() * 99 / 100]
    );
}

#[allow(dead_code)]
fn debug(g: &Graph, d: &placedb_verify::decide::Decision, truth: &[bool]) {
    for (key, gr) in &g.groups {
        let acc: Vec<_> = gr.best.iter().map(|&v| gr.members[v].input.id).collect();
        let bad: Vec<_> =
            acc.iter().filter(|&&id| !truth[id as usize - 1] && d.states[&id].0 == State::Accepted).collect();
        if !bad.is_empty() {
            for &&b in &bad {
                let m = g.member(b).unwrap();
                eprintln!(
                    "group {key:?} size {} best {} bad {b}: from along {:.0} to along {:.0}",
                    gr.members.len(),
                    gr.best.len(),
                    m.c.from.along,
                    m.c.to.along
                );
            }
        }
    }
}
