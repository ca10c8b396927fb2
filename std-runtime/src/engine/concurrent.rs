//! The concurrent SLAM schedule: tracking and mapping on one thread each, as
//! Co-SLAM runs them, instead of one step at a time with its rays split over
//! the threads.
//!
//! The tracking thread (the caller) owns a [`TrackingFrontEnd`] and a snapshot
//! [`SceneModel`]; the mapping thread drives the [`Mapper`] (keyframe insertion,
//! bundle adjustment, TSDF fusion). At each keyframe the tracker hands the frame
//! and its tracked pose to the mapper and keeps going.
//!
//! **Deterministic lag.** Frame `t >= 1` is tracked against exactly the map
//! published after the keyframe `K(t) = max(0, ke * floor((t - 1) / ke) - ke)`
//! (`ke` = `keyframe_every`): one keyframe behind the ray-parallel schedule,
//! which tracks `t` against keyframe `ke * floor((t - 1) / ke)`. So mapping of
//! keyframe `K` overlaps the tracking of the `ke` frames after it, and the
//! tracker waits when it is not done. The snapshot is copied right after the
//! keyframe `K + ke` is tracked and before it is handed over, while the mapper
//! is idle, so what the tracker reads never depends on timing; tracking and
//! mapping draw from their own random streams. Same input and seed: the same
//! trajectory, bit for bit.
//!
//! Keyframe poses the mapper refines reach the tracker only through the map:
//! its motion model continues from the tracked poses. Every frame is stored
//! relative to the tracked pose of its latest keyframe, so the final trajectory
//! follows the keyframes' final (bundle-adjusted) poses as in the ray-parallel
//! schedule.

use crate::dataset::Frame;
use crate::engine::parallel::{EvalTimes, ThreadedEvaluator, WorkerMemory};
use crate::engine::profile::TimedReceiver;
use crate::engine::refusion::{store_slots, Refusion};
use crate::report::profile::{PhaseSeconds, Profile};
use crate::report::summary::ConcurrentStats;
use anyhow::{anyhow, Context, Result};
use qqslam_core::camera::{Intrinsics, Pose};
use qqslam_core::rng::SplitMix64;
use qqslam_core::scene::{SceneError, SceneModel};
use qqslam_core::slam::{
    FrameReport, KeyframeKind, KeyframeOutcome, Mapper, RayEvaluator, SlamConfig, TrackingFrontEnd,
};
use qqslam_core::{Arena, ArenaPlan};
use std::collections::HashMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{mpsc, Mutex};
use std::time::Instant;

/// Keyframe `K(t)` whose map frame `t >= 1` is tracked against (see the module docs).
#[must_use]
pub fn map_for_frame(t: u32, keyframe_every: u32) -> u32 {
    let ke = keyframe_every.max(1);
    (ke * (t.saturating_sub(1) / ke)).saturating_sub(ke)
}

/// A keyframe for the mapping thread.
struct Job {
    frame: Frame,
    pose: Pose,
    index: u32,
    kind: KeyframeKind,
}

/// The mapping thread's answer to a [`Job`].
struct Done {
    index: u32,
    outcome: Result<KeyframeOutcome>,
    seconds: f64,
}

/// One tracked frame as the pipeline records it.
pub struct Tracked<'f> {
    /// Dataset index.
    pub dataset_index: usize,
    /// The frame (before it goes to the mapper).
    pub frame: &'f Frame,
    /// Its report. `reference_keyframe` is the keyframe's *frame index* until
    /// [`run`] returns the slots; `pose` is the tracked pose.
    pub report: FrameReport,
    /// Wall time of the frame on the tracking thread, ms.
    pub ms: f64,
}

/// Runs the concurrent schedule over `frames` (dataset index, decoded frame),
/// calling `on_frame` once per frame in order; returns the keyframe slot of each
/// keyframe frame index, the timings and the profile of both threads (its
/// decode, wait and re-fusion figures left for the caller). `mapper` ends
/// holding the final map.
#[allow(clippy::too_many_arguments)]
pub fn run(
    cfg: &SlamConfig,
    mapper: &mut Mapper<'_>,
    frames: mpsc::Receiver<(usize, crate::Result<Frame>)>,
    k: &Intrinsics,
    first_pose: Pose,
    init_threads: usize,
    tracking_threads: usize,
    mut refusion: Option<&mut Refusion>,
    mut on_frame: impl FnMut(Tracked<'_>) -> Result<()>,
) -> Result<(HashMap<u32, usize>, ConcurrentStats, Profile)> {
    let ke = cfg.keyframe_every.max(1);
    let plan: ArenaPlan = SceneModel::plan(&cfg.scene)?.then(TrackingFrontEnd::plan(cfg));
    let mut memory = crate::engine::memory::arena_buffer(plan.bytes());
    let mut arena = Arena::new(&mut memory);
    let mut snapshot = SceneModel::new(cfg.scene, &mut arena)?;
    let mut front = TrackingFrontEnd::new(*cfg, &mut arena)?;
    let mut track_memory: Vec<WorkerMemory> = (0..tracking_threads.max(1))
        .map(|_| WorkerMemory::new(&cfg.scene))
        .collect::<Result<_, _>>()?;
    // Keyframes handed to the mapper and not yet mapped: while there are any, the
    // tracker keeps to its own thread; otherwise it borrows the mapper's idle core.
    let mapping_jobs = AtomicUsize::new(0);
    let mut track_eval =
        ThreadedEvaluator::new(&cfg.scene, &mut track_memory)?.lend_while_idle(&mapping_jobs);
    // Separate streams: what each thread draws cannot depend on the other's timing.
    let mut track_rng = SplitMix64::new(cfg.seed ^ 0x7EAC_0000_0000_0001);
    let mut stats = ConcurrentStats::default();
    let shared = Mutex::new(mapper);
    let (job_tx, job_rx) = mpsc::channel::<Job>();
    let (done_tx, done_rx) = mpsc::channel::<Done>();
    let mut outcomes: HashMap<u32, KeyframeOutcome> = HashMap::new();

    let (mapping, frame_wait_seconds) = std::thread::scope(|s| -> Result<_> {
        let shared = &shared;
        let mapping_jobs = &mapping_jobs;
        let scene = cfg.scene;
        let k = *k;
        let seed = cfg.seed;
        let mapping_thread = s.spawn(move || -> Result<(EvalTimes, PhaseSeconds)> {
            let mut init_memory: Vec<WorkerMemory> = (0..init_threads.max(1))
                .map(|_| WorkerMemory::new(&scene))
                .collect::<Result<_, _>>()?;
            let mut init_eval = ThreadedEvaluator::new(&scene, &mut init_memory)?;
            let mut map_memory = vec![WorkerMemory::new(&scene)?];
            let mut map_eval = ThreadedEvaluator::new(&scene, &mut map_memory)?;
            let mut rng = SplitMix64::new(seed);
            for job in job_rx {
                let t = Instant::now();
                let outcome = match (shared.lock(), job.frame.view()) {
                    (Ok(mut m), Ok(view)) => {
                        let eval: &mut dyn RayEvaluator = if job.kind == KeyframeKind::Initial {
                            &mut init_eval
                        } else {
                            &mut map_eval
                        };
                        let added = m
                            .add_keyframe(&view, &k, job.pose, job.index, job.kind, &mut rng, eval)
                            .map_err(anyhow::Error::from);
                        init_eval.stop_phase();
                        map_eval.stop_phase();
                        match (added, refusion.as_deref_mut()) {
                            (Ok(o), Some(r)) => {
                                let slots = store_slots(m.keyframes());
                                let depth = &job.frame.depth;
                                let parts = map_eval.fusion_parts();
                                r.after_keyframe(
                                    o.slot,
                                    depth,
                                    &slots,
                                    m.model_mut().tsdf_mut(),
                                    &k,
                                    parts,
                                    &mut |p| map_eval.run_fusion(p),
                                )
                                .map(|()| o)
                            }
                            (added, _) => added,
                        }
                    }
                    _ => Err(SceneError::BadConfig.into()),
                };
                let failed = outcome.is_err();
                mapping_jobs.fetch_sub(1, Ordering::Relaxed);
                let done = Done {
                    index: job.index,
                    outcome,
                    seconds: t.elapsed().as_secs_f64(),
                };
                if done_tx.send(done).is_err() || failed {
                    break;
                }
            }
            let mut times = init_eval.times();
            let map = map_eval.times();
            times.tracking.add(&map.tracking);
            times.mapping.add(&map.mapping);
            let mut phases = init_eval.phases();
            phases.add(&map_eval.phases());
            Ok((times, phases))
        });

        // Blocks until keyframe `index` is mapped; returns its wait in seconds.
        let wait_for = |index: u32,
                        outcomes: &mut HashMap<u32, KeyframeOutcome>,
                        busy: &mut f64|
         -> Result<f64> {
            let t = Instant::now();
            while !outcomes.contains_key(&index) {
                let d = done_rx
                    .recv()
                    .map_err(|_| anyhow!("the mapping thread stopped"))?;
                let o = d
                    .outcome
                    .with_context(|| format!("mapping keyframe {}", d.index))?;
                if d.index != 0 {
                    *busy += d.seconds;
                }
                outcomes.insert(d.index, o);
            }
            Ok(t.elapsed().as_secs_f64())
        };
        let copy = |snapshot: &mut SceneModel<'_>| -> Result<f64> {
            let t = Instant::now();
            let m = shared
                .lock()
                .map_err(|_| anyhow!("the mapping thread panicked"))?;
            snapshot.copy_from(m.model())?;
            Ok(t.elapsed().as_secs_f64())
        };

        let mut have: Option<u32> = None;
        let (mut last_kf, mut last_kf_pose) = (0u32, first_pose);
        let mut previous_timestamp: Option<f64> = None;
        let mut received = TimedReceiver::new(frames);
        let tracking = (|| -> Result<()> {
            for (n, (i, frame)) in received.by_ref().enumerate() {
                let frame = frame?;
                if let Some(t) = previous_timestamp.replace(frame.timestamp) {
                    front.set_interval((frame.timestamp - t) as f32);
                }
                let n = u32::try_from(n).context("too many frames")?;
                let t0 = Instant::now();
                let mut report = FrameReport {
                    index: n,
                    pose: first_pose,
                    tracking: None,
                    keyframe: None,
                    bundle: None,
                    fell_back: false,
                    reference_keyframe: last_kf as usize,
                    relative: Pose::IDENTITY,
                };
                if n == 0 {
                    // The mapper initialises the map on every thread; the tracker waits.
                    mapping_jobs.fetch_add(1, Ordering::Relaxed);
                    job_tx
                        .send(Job {
                            frame: frame.clone(),
                            pose: first_pose,
                            index: 0,
                            kind: KeyframeKind::Initial,
                        })
                        .map_err(|_| anyhow!("the mapping thread stopped"))?;
                    let mut unused = 0.0;
                    stats.init_seconds = wait_for(0, &mut outcomes, &mut unused)?;
                    let o = outcomes[&0];
                    copy(&mut snapshot)?;
                    have = Some(0);
                    last_kf_pose = o.pose;
                    report.pose = o.pose;
                    report.keyframe = Some(o.slot);
                    report.bundle = Some(o.bundle);
                    front.finish(o.pose);
                    let ms = t0.elapsed().as_secs_f64() * 1e3;
                    on_frame(Tracked {
                        dataset_index: i,
                        frame: &frame,
                        report,
                        ms,
                    })?;
                    continue;
                }
                let view = frame.view().with_context(|| format!("frame {i}"))?;
                let t = Instant::now();
                let tracked = front.track(&snapshot, &view, &k, &mut track_rng, &mut track_eval);
                track_eval.stop_phase();
                let tracked = tracked?;
                stats.tracking_busy_seconds += t.elapsed().as_secs_f64();
                report.pose = tracked.pose;
                report.tracking = Some(tracked.tracking);
                report.fell_back = tracked.fell_back;
                let keyframe = front.is_keyframe(n);
                if keyframe {
                    last_kf = n;
                    last_kf_pose = tracked.pose;
                    report.keyframe = Some(usize::MAX);
                }
                report.reference_keyframe = last_kf as usize;
                report.relative = last_kf_pose.inverse().compose(&tracked.pose);
                front.finish(tracked.pose);
                // The next frame's map, taken before this keyframe can change it.
                let need = map_for_frame(n + 1, ke);
                if have != Some(need) {
                    stats.tracking_wait_seconds +=
                        wait_for(need, &mut outcomes, &mut stats.mapping_busy_seconds)?;
                    stats.copy_seconds += copy(&mut snapshot)?;
                    stats.copies += 1;
                    have = Some(need);
                }
                let ms = t0.elapsed().as_secs_f64() * 1e3;
                on_frame(Tracked {
                    dataset_index: i,
                    frame: &frame,
                    report,
                    ms,
                })?;
                if keyframe {
                    mapping_jobs.fetch_add(1, Ordering::Relaxed);
                    job_tx
                        .send(Job {
                            frame,
                            pose: tracked.pose,
                            index: n,
                            kind: KeyframeKind::Tracked,
                        })
                        .map_err(|_| anyhow!("the mapping thread stopped"))?;
                }
            }
            Ok(())
        })();
        drop(job_tx);
        // Collect the remaining keyframes (the mapper finishes its queue).
        let mut tail = Ok(());
        if tracking.is_ok() {
            while let Ok(d) = done_rx.recv() {
                match d.outcome {
                    Ok(o) => {
                        stats.mapping_busy_seconds += d.seconds;
                        outcomes.insert(d.index, o);
                    }
                    Err(e) => {
                        tail = Err(e).with_context(|| format!("mapping keyframe {}", d.index));
                        break;
                    }
                }
            }
        }
        drop(done_rx);
        let joined = mapping_thread
            .join()
            .map_err(|_| anyhow!("the mapping thread panicked"))?;
        tracking?;
        tail?;
        joined.map(|j| (j, received.waited))
    })?;
    let track_times = track_eval.times();
    stats.tracking_eval_seconds = track_times.tracking.seconds;
    stats.tracking_evaluations = track_times.tracking.batches;
    stats.tracking_single_thread_evaluations = if track_eval.threads() > 1 {
        track_eval.single_thread_calls()
    } else {
        stats.tracking_evaluations
    };
    let (map_times, map_phases) = mapping;
    stats.mapping_eval_seconds = map_times.mapping.seconds;
    stats.mapping_evaluations = map_times.mapping.batches;
    let mut phases = track_eval.phases();
    phases.add(&map_phases);
    let mut tracking = track_times.tracking;
    tracking.add(&map_times.tracking);
    let mut mapping = map_times.mapping;
    mapping.add(&track_times.mapping);
    let profile = Profile {
        frame_wait_seconds,
        phases,
        snapshot_copy_seconds: stats.copy_seconds,
        tracking,
        mapping,
        ..Profile::default()
    };
    let slots = outcomes.iter().map(|(&i, o)| (i, o.slot)).collect();
    Ok((slots, stats, profile))
}

#[cfg(test)]
mod tests {
    use super::map_for_frame;

    #[test]
    fn tracking_runs_one_keyframe_behind_the_in_step_schedule() {
        // Keyframes every 5: frames 1..=10 see the initial map, 11..=15 keyframe
        // 5's, 16..=20 keyframe 10's.
        let maps: Vec<u32> = (1..=21).map(|t| map_for_frame(t, 5)).collect();
        let mut want = vec![0; 10];
        want.extend([5; 5]);
        want.extend([10; 5]);
        want.push(15);
        assert_eq!(maps, want);
        // Every frame: one frame behind.
        assert_eq!(
            (1..=4).map(|t| map_for_frame(t, 1)).collect::<Vec<_>>(),
            [0, 0, 1, 2]
        );
    }
}
