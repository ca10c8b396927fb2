//! The clocks behind a run's [`Profile`]: wall time per loop phase on the
//! thread that ran it ([`PhaseClock`], fed by the core's
//! [`RayEvaluator::enter`](qqslam_core::slam::RayEvaluator::enter)), thread
//! time per stage of the loss evaluations ([`StageClock`]) and the wait for
//! decoded frames ([`TimedReceiver`]).

#[cfg(doc)]
use crate::report::profile::Profile;
use crate::report::profile::{PhaseSeconds, StageSeconds};
use qqslam_core::scene::Stage;
use qqslam_core::slam::Phase;
use std::time::Instant;

/// Attributes the wall time between [`Self::enter`] calls to the phase entered.
#[derive(Debug, Default)]
pub struct PhaseClock {
    current: Option<(Phase, Instant)>,
    seconds: PhaseSeconds,
}

impl PhaseClock {
    /// Ends the current phase, if any, and starts `phase`.
    pub fn enter(&mut self, phase: Phase) {
        self.stop();
        self.current = Some((phase, Instant::now()));
    }

    /// Ends the current phase: the thread has left the core's loop.
    pub fn stop(&mut self) {
        if let Some((phase, start)) = self.current.take() {
            *self.seconds.slot(phase) += start.elapsed().as_secs_f64();
        }
    }

    /// Seconds of the phases ended so far.
    #[must_use]
    pub fn seconds(&self) -> PhaseSeconds {
        self.seconds
    }
}

/// Times the stages of the chunks one thread evaluates: pass
/// [`Self::mark`] as the core's `on_stage` callback.
#[derive(Debug)]
pub struct StageClock {
    last: Instant,
}

impl StageClock {
    /// Starts timing now.
    #[must_use]
    pub fn start() -> Self {
        Self {
            last: Instant::now(),
        }
    }

    /// `stage` ended now: the time since the previous mark goes to it.
    pub fn mark(&mut self, stage: Stage, into: &mut StageSeconds) {
        let now = Instant::now();
        if let Some(s) = into.slot(stage) {
            *s += (now - self.last).as_secs_f64();
        }
        self.last = now;
    }
}

/// The items of a channel, counting the seconds spent waiting for them.
#[derive(Debug)]
pub struct TimedReceiver<T> {
    rx: std::sync::mpsc::Receiver<T>,
    /// Seconds blocked in [`Iterator::next`] so far.
    pub waited: f64,
}

impl<T> TimedReceiver<T> {
    /// Iterates `rx` until its senders are gone.
    #[must_use]
    pub fn new(rx: std::sync::mpsc::Receiver<T>) -> Self {
        Self { rx, waited: 0.0 }
    }
}

impl<T> Iterator for TimedReceiver<T> {
    type Item = T;

    fn next(&mut self) -> Option<T> {
        let t = Instant::now();
        let item = self.rx.recv().ok();
        self.waited += t.elapsed().as_secs_f64();
        item
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_clock_gives_time_to_the_phase_entered_last() {
        let mut c = PhaseClock::default();
        c.enter(Phase::Fusion);
        std::thread::sleep(std::time::Duration::from_millis(20));
        c.enter(Phase::Mapping);
        std::thread::sleep(std::time::Duration::from_millis(5));
        c.stop();
        c.stop();
        let s = c.seconds();
        assert!(s.fusion >= 0.02 && s.mapping >= 0.005, "{s:?}");
        assert_eq!((s.tracking, s.keyframe_store), (0.0, 0.0));
    }
}
