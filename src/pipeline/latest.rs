//! The live hand-over policy: a single slot between a producer (the
//! synchronizer's frame sets) and a slower consumer (reconstruction). Putting
//! replaces what is waiting, so the consumer always gets the newest set and
//! memory stays bounded; every replaced item is counted, never silently lost.
//! Replay does not use this: it hands every set on, in order.

use std::sync::{Condvar, Mutex};
use std::time::Duration;

/// What [`LatestSlot::take`] found.
#[derive(Debug, PartialEq, Eq)]
pub enum Taken<T> {
    /// The newest item.
    Item(T),
    /// Nothing arrived within the timeout.
    Empty,
    /// The producer closed the slot and nothing is left.
    Closed,
}

struct State<T> {
    item: Option<T>,
    replaced: u64,
    closed: bool,
}

/// A one-item, newest-wins channel.
pub struct LatestSlot<T> {
    state: Mutex<State<T>>,
    ready: Condvar,
}

impl<T> Default for LatestSlot<T> {
    fn default() -> Self {
        LatestSlot {
            state: Mutex::new(State {
                item: None,
                replaced: 0,
                closed: false,
            }),
            ready: Condvar::new(),
        }
    }
}

impl<T> LatestSlot<T> {
    /// Puts an item, replacing (and counting) one not yet taken.
    pub fn put(&self, item: T) {
        let mut state = self.lock();
        if state.item.replace(item).is_some() {
            state.replaced += 1;
        }
        self.ready.notify_one();
    }

    /// Takes the newest item, waiting up to `timeout` for one.
    pub fn take(&self, timeout: Duration) -> Taken<T> {
        let state = self.lock();
        let (mut state, _) = self
            .ready
            .wait_timeout_while(state, timeout, |s| s.item.is_none() && !s.closed)
            .unwrap_or_else(|poisoned| poisoned.into_inner());
        match state.item.take() {
            Some(item) => Taken::Item(item),
            None if state.closed => Taken::Closed,
            None => Taken::Empty,
        }
    }

    /// No more items will come; a waiting consumer wakes.
    pub fn close(&self) {
        self.lock().closed = true;
        self.ready.notify_all();
    }

    /// Items replaced before they were taken (dropped by the live policy).
    pub fn replaced(&self) -> u64 {
        self.lock().replaced
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State<T>> {
        // A panic while holding the lock cannot leave the state inconsistent.
        self.state
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn newest_wins_and_replacements_are_counted() {
        let slot = LatestSlot::default();
        for set in 1..=3 {
            slot.put(set);
        }
        assert_eq!(slot.take(Duration::ZERO), Taken::Item(3));
        assert_eq!(slot.replaced(), 2);
        assert_eq!(slot.take(Duration::from_millis(1)), Taken::Empty);
    }

    #[test]
    fn closing_wakes_the_consumer_after_the_last_item() {
        let slot = LatestSlot::default();
        std::thread::scope(|scope| {
            let consumer = scope.spawn(|| {
                let mut got = Vec::new();
                loop {
                    match slot.take(Duration::from_secs(10)) {
                        Taken::Item(i) => got.push(i),
                        Taken::Empty => panic!("watchdog: no wake-up within 10 s"),
                        Taken::Closed => return got,
                    }
                }
            });
            slot.put(7);
            std::thread::sleep(Duration::from_millis(20));
            slot.close();
            let got = consumer.join().unwrap();
            // The item put before closing is still delivered.
            assert_eq!(got, vec![7]);
        });
    }
}
