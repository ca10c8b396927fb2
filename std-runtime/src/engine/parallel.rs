//! Ray-parallel evaluation of the loss and its gradients on several threads.
//!
//! A batch is split into contiguous runs of whole chunks, one per thread; each
//! thread has its own chunk scratch, parameter gradients and pose gradients, and
//! the calling thread sums them in a fixed order, so results are deterministic for
//! a given thread count. A tracking batch (one pose, no map gradients) is summed
//! chunk by chunk in batch order instead, exactly as one thread sums it, so its
//! result does not depend on the thread count at all: a tracker may then use a
//! core only while it is idle ([`ThreadedEvaluator::lend_while_idle`]) and stay
//! deterministic.

use crate::engine::profile::{PhaseClock, StageClock};
use crate::report::profile::{BatchProfile, PhaseSeconds, StageSeconds};
use qqslam_core::render::{LossNormalizers, LossTerms};
use qqslam_core::scene::{
    ChunkScratch, MapOptimizer, ModelGrads, Ray, SceneConfig, SceneError, SceneModel,
};
use qqslam_core::slam::{evaluate_chunks_staged, GradientRequest, Phase, PoseGroups, RayEvaluator};
use qqslam_core::tsdf::{run_in_turn, FusePart, MAX_FUSE_PARTS};
use qqslam_core::Arena;
use qqslam_core::ShapeError;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

/// Memory of one worker: owned bytes that its scratch and gradients are carved from.
pub struct WorkerMemory {
    bytes: Vec<u8>,
}

impl WorkerMemory {
    /// Memory for one worker of a model with `config`.
    pub fn new(config: &SceneConfig) -> Result<Self, SceneError> {
        let plan = ChunkScratch::plan(config)?.then(ModelGrads::plan(config)?);
        Ok(Self {
            bytes: crate::engine::memory::arena_buffer(plan.bytes()),
        })
    }
}

struct Worker<'a> {
    chunk: ChunkScratch<'a>,
    grads: ModelGrads<'a>,
    pose_grads: Vec<[f32; 6]>,
    /// Per chunk of a tracking batch: its loss terms and pose gradient.
    chunk_results: Vec<(LossTerms, [f32; 6])>,
    /// This thread's stage times in the current batch.
    stages: StageSeconds,
}

/// An evaluator's batches per kind of request.
#[derive(Clone, Copy, Debug, Default)]
pub struct EvalTimes {
    /// Tracking batches ([`GradientRequest::Pose`]).
    pub tracking: BatchProfile,
    /// Mapping batches ([`GradientRequest::Map`]) and optimiser steps.
    pub mapping: BatchProfile,
}

/// A [`RayEvaluator`] over `threads` threads (the calling thread is one of them).
/// It times its own batches and their stages ([`Self::times`]) and the loop
/// phases the core announces ([`Self::phases`]), so no wrapper has to restate
/// the trait's forwarding.
pub struct ThreadedEvaluator<'a> {
    workers: Vec<Worker<'a>>,
    /// While nonzero, evaluate on the calling thread alone (another thread of
    /// the process, e.g. the mapper with keyframes to map, uses the other cores).
    busy: Option<&'a AtomicUsize>,
    single_thread_calls: usize,
    times: EvalTimes,
    phases: PhaseClock,
}

impl<'a> ThreadedEvaluator<'a> {
    /// One worker per element of `memory`.
    pub fn new(config: &SceneConfig, memory: &'a mut [WorkerMemory]) -> Result<Self, SceneError> {
        let mut workers = Vec::with_capacity(memory.len());
        for m in memory.iter_mut() {
            let mut arena = Arena::new(&mut m.bytes);
            let chunk = ChunkScratch::new(config, &mut arena)?;
            let grads = ModelGrads::new(config, &mut arena)?;
            workers.push(Worker {
                chunk,
                grads,
                pose_grads: Vec::new(),
                chunk_results: Vec::new(),
                stages: StageSeconds::default(),
            });
        }
        if workers.is_empty() {
            return Err(SceneError::BadConfig);
        }
        Ok(Self {
            workers,
            busy: None,
            single_thread_calls: 0,
            times: EvalTimes::default(),
            phases: PhaseClock::default(),
        })
    }

    /// Threads used.
    pub fn threads(&self) -> usize {
        self.workers.len()
    }

    /// Threads a TSDF fusion pass runs on: all of them, unless the lender is busy.
    fn fusion_threads(&self) -> usize {
        if self.busy.is_some_and(|b| b.load(Ordering::Relaxed) > 0) {
            1
        } else {
            self.workers.len()
        }
    }

    /// Evaluates on the calling thread alone whenever `busy` is nonzero: the
    /// other threads only borrow cores that the counter's owner leaves idle. Tracking
    /// batches give the same result either way (see the module docs); other
    /// batches would depend on the timing, so only a tracker should lend.
    #[must_use]
    pub fn lend_while_idle(mut self, busy: &'a AtomicUsize) -> Self {
        self.busy = Some(busy);
        self
    }

    /// Evaluations that ran on one thread because the lender was busy.
    pub fn single_thread_calls(&self) -> usize {
        self.single_thread_calls
    }

    /// The batches evaluated so far.
    pub fn times(&self) -> EvalTimes {
        self.times
    }

    /// Ends the current loop phase (the calling thread left the core's loop).
    pub fn stop_phase(&mut self) {
        self.phases.stop();
    }

    /// Seconds of the loop phases ended so far on the calling thread.
    pub fn phases(&self) -> PhaseSeconds {
        self.phases.seconds()
    }

    /// A tracking batch (pose gradients of one group, no map gradients) on
    /// `threads` threads, summed chunk by chunk in batch order as
    /// [`evaluate_chunks`] sums them on one thread: the same bits whatever
    /// `threads` is.
    #[allow(clippy::too_many_arguments)]
    fn evaluate_tracking(
        &mut self,
        model: &SceneModel<'_>,
        rays: &[Ray],
        z: &[f32],
        norm: &LossNormalizers,
        centres: &[qqslam_core::glam::Vec3],
        out: &mut [[f32; 6]],
        threads: usize,
    ) -> Result<LossTerms, SceneError> {
        let per_ray = model.samples_per_ray(rays.len(), z.len())?;
        let cr = model.config().chunk_rays;
        let chunks = rays.len().div_ceil(cr);
        let per_thread = chunks.div_ceil(threads);
        let batch_points = z.len();
        let jobs: Vec<_> = numbered(&mut self.workers, threads)
            .map(|(t, w)| {
                let own_chunks = thread_span(t, per_thread, chunks);
                move || -> Result<(), SceneError> {
                    w.chunk_results.clear();
                    let mut clock = StageClock::start();
                    for c in own_chunks {
                        let (lo, hi) = (c * cr, ((c + 1) * cr).min(rays.len()));
                        let mut g = [[0.0f32; 6]; 1];
                        let request = GradientRequest::Pose(PoseGroups {
                            groups: None,
                            centres,
                            grads: &mut g,
                        });
                        let (rc, zc) = (&rays[lo..hi], &z[lo * per_ray..hi * per_ray]);
                        let t = evaluate_chunks_staged(
                            model,
                            rc,
                            zc,
                            norm,
                            batch_points,
                            &mut w.chunk,
                            request,
                            &mut |s| clock.mark(s, &mut w.stages),
                        )?;
                        w.chunk_results.push((t, g[0]));
                    }
                    Ok(())
                }
            })
            .collect();
        let results = run_jobs(jobs);
        results.into_iter().collect::<Result<(), _>>()?;
        let mut terms = LossTerms::default();
        let o = out.first_mut().ok_or(SceneError::BadConfig)?;
        for w in self.workers.iter().take(threads) {
            for (t, g) in &w.chunk_results {
                terms.add(t);
                for j in 0..6 {
                    o[j] += g[j];
                }
            }
        }
        Ok(terms)
    }
}

impl RayEvaluator for ThreadedEvaluator<'_> {
    fn evaluate(
        &mut self,
        model: &SceneModel<'_>,
        rays: &[Ray],
        z: &[f32],
        norm: &LossNormalizers,
        request: GradientRequest<'_, '_>,
    ) -> Result<LossTerms, SceneError> {
        let map = matches!(request, GradientRequest::Map { .. });
        let t = Instant::now();
        // The whole batch is timed, whichever way it returns.
        let r = (|| -> Result<LossTerms, SceneError> {
            let cfg = model.config();
            let per_ray = model.samples_per_ray(rays.len(), z.len())?;
            let chunks = rays.len().div_ceil(cfg.chunk_rays);
            let mut threads = self.workers.len().min(chunks.max(1));
            if threads > 1 && self.busy.is_some_and(|b| b.load(Ordering::Relaxed) > 0) {
                threads = 1;
                self.single_thread_calls += 1;
            }
            let batch_points = z.len();
            if threads <= 1 {
                let Worker { chunk, stages, .. } = &mut self.workers[0];
                let mut clock = StageClock::start();
                let on_stage = &mut |s| clock.mark(s, stages);
                return evaluate_chunks_staged(
                    model,
                    rays,
                    z,
                    norm,
                    batch_points,
                    chunk,
                    request,
                    on_stage,
                );
            }
            let (mut grads, mut poses) = match request {
                GradientRequest::Pose(p) => (None, Some(p)),
                GradientRequest::Map { grads, poses } => (Some(grads), poses),
            };
            if grads.is_none() {
                let one_pose = poses
                    .as_mut()
                    .filter(|p| p.groups.is_none() && p.grads.len() == 1);
                if let Some(p) = one_pose {
                    let centres = p.centres;
                    return self.evaluate_tracking(model, rays, z, norm, centres, p.grads, threads);
                }
            }
            let groups_len = poses.as_ref().map_or(0, |p| p.grads.len());
            let group_ids = poses.as_ref().and_then(|p| p.groups);
            let centres = poses.as_ref().map_or(&[][..], |p| p.centres);
            // Contiguous runs of whole chunks.
            let per_thread = chunks.div_ceil(threads) * cfg.chunk_rays;
            let want_params = grads.is_some();
            let want_poses = poses.is_some();
            // The calling thread takes the first run and accumulates straight into the
            // caller's gradients; the others into their own, summed afterwards.
            let mut caller_grads = grads.as_deref_mut();
            let jobs: Vec<_> = numbered(&mut self.workers, threads)
                .map(|(t, w)| {
                    let core::ops::Range { start: lo, end: hi } =
                        thread_span(t, per_thread, rays.len());
                    let target = if t == 0 { caller_grads.take() } else { None };
                    move || -> Result<LossTerms, SceneError> {
                        let Worker {
                            chunk,
                            grads: own,
                            pose_grads,
                            stages,
                            ..
                        } = w;
                        let mut clock = StageClock::start();
                        let on_stage = &mut |s| clock.mark(s, stages);
                        pose_grads.clear();
                        pose_grads.resize(groups_len, [0.0; 6]);
                        let pg = want_poses.then(|| PoseGroups {
                            groups: group_ids.map(|g| &g[lo.min(g.len())..hi.min(g.len())]),
                            centres,
                            grads: &mut pose_grads[..],
                        });
                        let (rays, zr) = (&rays[lo..hi], &z[lo * per_ray..hi * per_ray]);
                        // Two arms: the caller's and a worker's gradients live in different arenas.
                        match (want_params, target) {
                            (true, Some(g)) => {
                                let request = GradientRequest::Map {
                                    grads: g,
                                    poses: pg,
                                };
                                evaluate_chunks_staged(
                                    model,
                                    rays,
                                    zr,
                                    norm,
                                    batch_points,
                                    chunk,
                                    request,
                                    on_stage,
                                )
                            }
                            (true, None) => {
                                own.zero();
                                let request = GradientRequest::Map {
                                    grads: own,
                                    poses: pg,
                                };
                                evaluate_chunks_staged(
                                    model,
                                    rays,
                                    zr,
                                    norm,
                                    batch_points,
                                    chunk,
                                    request,
                                    on_stage,
                                )
                            }
                            (false, _) => match pg {
                                Some(p) => evaluate_chunks_staged(
                                    model,
                                    rays,
                                    zr,
                                    norm,
                                    batch_points,
                                    chunk,
                                    GradientRequest::Pose(p),
                                    on_stage,
                                ),
                                None => Err(SceneError::BadConfig),
                            },
                        }
                    }
                })
                .collect();
            let results = run_jobs(jobs);
            let mut terms = LossTerms::default();
            for r in results {
                terms.add(&r?);
            }
            if let Some(g) = grads {
                // Elementwise, worker by worker in a fixed order: the same sums as a
                // serial `g.add(w)` loop, with the hash table split across the threads.
                let others: Vec<&[f32]> = self
                    .workers
                    .iter()
                    .take(threads)
                    .skip(1)
                    .map(|w| &*w.grads.table)
                    .collect();
                for_each_part(g.table, threads, |lo, part| {
                    let len = part.len();
                    for o in &others {
                        let src = o.get(lo..lo + len).unwrap_or(&[]);
                        for (a, b) in part.iter_mut().zip(src) {
                            *a += b;
                        }
                    }
                });
                for w in self.workers.iter().take(threads).skip(1) {
                    for (a, b) in [
                        (&mut *g.codes, &*w.grads.codes),
                        (&mut *g.sdf, &*w.grads.sdf),
                        (&mut *g.rgb, &*w.grads.rgb),
                    ] {
                        for (x, y) in a.iter_mut().zip(b) {
                            *x += y;
                        }
                    }
                }
            }
            if let Some(p) = poses {
                for w in self.workers.iter().take(threads) {
                    for (a, b) in p.grads.iter_mut().zip(&w.pose_grads) {
                        for j in 0..6 {
                            a[j] += b[j];
                        }
                    }
                }
            }
            Ok(terms)
        })();
        let dt = t.elapsed().as_secs_f64();
        let kind = if map {
            &mut self.times.mapping
        } else {
            &mut self.times.tracking
        };
        kind.seconds += dt;
        kind.batches += 1;
        for w in &mut self.workers {
            kind.stages.add(&w.stages);
            w.stages = StageSeconds::default();
        }
        r
    }

    fn zero_grads(&mut self, grads: &mut ModelGrads<'_>) {
        let t = Instant::now();
        for_each_part(grads.table, self.workers.len(), |_, part| part.fill(0.0));
        grads.codes.fill(0.0);
        grads.sdf.fill(0.0);
        grads.rgb.fill(0.0);
        self.times.mapping.optimizer_seconds += t.elapsed().as_secs_f64();
    }

    fn optimizer_step(
        &mut self,
        optimizer: &mut MapOptimizer<'_>,
        model: &mut SceneModel<'_>,
        grads: &ModelGrads<'_>,
    ) -> Result<(), SceneError> {
        let t = Instant::now();
        let r = self.optimizer_step_threaded(optimizer, model, grads);
        self.times.mapping.optimizer_seconds += t.elapsed().as_secs_f64();
        r
    }

    fn fusion_parts(&self) -> usize {
        let threads = self.fusion_threads();
        if threads > 1 {
            // Several slabs per thread: the frustum's cross-section, and so a
            // slab's work, changes along the volume.
            (FUSION_PARTS_PER_THREAD * threads).min(MAX_FUSE_PARTS)
        } else {
            1
        }
    }

    fn run_fusion(&mut self, parts: &mut [FusePart<'_>]) {
        let threads = self.fusion_threads().min(parts.len()).max(1);
        if threads == 1 {
            run_in_turn(parts);
            return;
        }
        // Thread `t` takes parts `t, t + threads, ...`: near and far slabs mixed.
        let mut lanes: Vec<Vec<&mut FusePart<'_>>> = (0..threads).map(|_| Vec::new()).collect();
        for (i, part) in parts.iter_mut().enumerate() {
            lanes[i % threads].push(part);
        }
        let jobs: Vec<_> = lanes
            .into_iter()
            .map(|lane| {
                move || {
                    for part in lane {
                        part.run();
                    }
                }
            })
            .collect();
        run_jobs(jobs);
    }

    fn enter(&mut self, phase: Phase) {
        self.phases.enter(phase);
    }
}

impl ThreadedEvaluator<'_> {
    /// [`RayEvaluator::optimizer_step`] with the hash table's update split
    /// across the threads.
    fn optimizer_step_threaded(
        &mut self,
        optimizer: &mut MapOptimizer<'_>,
        model: &mut SceneModel<'_>,
        grads: &ModelGrads<'_>,
    ) -> Result<(), SceneError> {
        let threads = self.workers.len();
        optimizer.step_with(model, grads, &mut |step, p, g, m, v| {
            if threads <= 1 || p.len() < PARALLEL_MIN {
                return step.apply(p, g, m, v);
            }
            let part = part_len(p.len(), threads);
            let results: Vec<Result<(), ShapeError>> = std::thread::scope(|s| {
                let mut parts = p
                    .chunks_mut(part)
                    .zip(g.chunks(part))
                    .zip(m.chunks_mut(part))
                    .zip(v.chunks_mut(part));
                let first = parts.next();
                let handles: Vec<_> = parts
                    .map(|(((p, g), m), v)| s.spawn(move || step.apply(p, g, m, v)))
                    .collect();
                let mut out = vec![first.map_or(Ok(()), |(((p, g), m), v)| step.apply(p, g, m, v))];
                for h in handles {
                    out.push(join(h));
                }
                out
            });
            results.into_iter().collect()
        })
    }
}

/// The first `threads` workers with their numbers (the calling thread is 0).
fn numbered<'w, 'a>(
    workers: &'w mut [Worker<'a>],
    threads: usize,
) -> impl Iterator<Item = (usize, &'w mut Worker<'a>)> {
    workers.iter_mut().take(threads).enumerate()
}

/// Worker `t`'s contiguous share of `0..len` when each takes `per_thread`
/// items (empty once the items run out).
fn thread_span(t: usize, per_thread: usize, len: usize) -> core::ops::Range<usize> {
    (t * per_thread).min(len)..((t + 1) * per_thread).min(len)
}

/// Runs `jobs` on scoped threads, the first on the calling thread, and returns
/// their results in job order.
fn run_jobs<R: Send, F: FnOnce() -> R + Send>(jobs: Vec<F>) -> Vec<R> {
    std::thread::scope(|s| {
        let mut jobs = jobs.into_iter();
        let first = jobs.next();
        let handles: Vec<_> = jobs.map(|j| s.spawn(j)).collect();
        let mut out = Vec::with_capacity(handles.len() + 1);
        out.extend(first.map(|j| j()));
        out.extend(handles.into_iter().map(join));
        out
    })
}

/// A worker's result; a worker's panic (a bug, never bad input) continues on
/// the calling thread rather than passing for an error of the input.
fn join<R>(h: std::thread::ScopedJoinHandle<'_, R>) -> R {
    h.join()
        .unwrap_or_else(|payload| std::panic::resume_unwind(payload))
}

/// Slabs per thread of a TSDF fusion pass.
const FUSION_PARTS_PER_THREAD: usize = 4;

/// Below this many floats a split is not worth a thread spawn.
const PARALLEL_MIN: usize = 1 << 16;

/// Part length of a `len`-element split into `parts` (a multiple of 16 floats,
/// so parts start on cache lines).
fn part_len(len: usize, parts: usize) -> usize {
    len.div_ceil(parts.max(1)).next_multiple_of(16).max(16)
}

/// Runs `f(offset, part)` on contiguous parts of `data`, one per thread (the
/// calling thread takes the first); small slices stay on the calling thread.
fn for_each_part(data: &mut [f32], threads: usize, f: impl Fn(usize, &mut [f32]) + Sync) {
    if threads <= 1 || data.len() < PARALLEL_MIN {
        f(0, data);
        return;
    }
    let part = part_len(data.len(), threads);
    let f = &f;
    std::thread::scope(|s| {
        let mut parts = data.chunks_mut(part).enumerate();
        let first = parts.next();
        for (k, p) in parts {
            s.spawn(move || f(k * part, p));
        }
        if let Some((_, p)) = first {
            f(0, p);
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    type Job = Box<dyn FnOnce() -> Result<(), SceneError> + Send>;

    #[test]
    fn a_workers_panic_continues_on_the_calling_thread() {
        let jobs: Vec<Job> = vec![Box::new(|| Ok(())), Box::new(|| panic!("worker bug"))];
        let caught = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| run_jobs(jobs)));
        let payload = caught.expect_err("a worker's panic must not pass for a result");
        assert_eq!(payload.downcast_ref::<&str>(), Some(&"worker bug"));
        let jobs: Vec<Job> = vec![Box::new(|| Ok(())), Box::new(|| Err(SceneError::BadConfig))];
        assert_eq!(run_jobs(jobs), [Ok(()), Err(SceneError::BadConfig)]);
    }
}
