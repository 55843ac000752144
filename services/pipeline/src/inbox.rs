//! The fuser's inbox, a pure core: frames wait here for their R3DF. No I/O and no clock; the fuser's
//! loop admits each frame as it arrives (kept, or rejected with why) and takes each R3DF's frame.
//!
//! Rules: a kept frame waits until its R3DF comes, at most [`Inbox::capacity`] of them (the oldest
//! goes first, counted unmatched); an R3DF takes its own frame and drops every older waiting frame —
//! R3DFs come in frame order, so those will never get one (counted unmatched); an R3DF whose frame
//! was rejected is skipped (the rejection was counted already); an R3DF whose frame never arrived is
//! counted unmatched. Rejected ids are remembered, bounded the same way.

use std::collections::{BTreeMap, BTreeSet};

/// What an R3DF found.
#[derive(Debug, PartialEq, Eq)]
pub enum Take<T> {
    /// Its frame, to fuse with.
    Frame(T),
    /// Its frame was rejected on arrival: skip the R3DF.
    Rejected,
    /// Its frame is not here (never came, or pushed out): skip, counted in [`Inbox::unmatched`].
    Missing,
}

/// Frames waiting for their R3DF (`T`: what the fuser read of a frame).
#[derive(Debug)]
pub struct Inbox<T> {
    pending: BTreeMap<u64, T>,
    rejected: BTreeSet<u64>,
    capacity: usize,
    /// Frames that never met their R3DF, and R3DFs that never met their frame.
    pub unmatched: u64,
}

impl<T> Inbox<T> {
    /// An inbox holding at most `capacity` waiting frames (and as many rejected ids).
    pub fn new(capacity: usize) -> Self {
        Self {
            pending: BTreeMap::new(),
            rejected: BTreeSet::new(),
            capacity: capacity.max(1),
            unmatched: 0,
        }
    }

    /// Most frames held.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Frame `id` arrived: `Ok` keeps what was read of it, `Err` marks it rejected.
    pub fn admit<E>(&mut self, id: u64, read: Result<T, E>) -> Result<(), E> {
        match read {
            Ok(v) => {
                self.pending.insert(id, v);
                while self.pending.len() > self.capacity {
                    self.pending.pop_first();
                    self.unmatched += 1;
                }
                Ok(())
            }
            Err(e) => {
                self.rejected.insert(id);
                while self.rejected.len() > self.capacity {
                    self.rejected.pop_first();
                }
                Err(e)
            }
        }
    }

    /// Whether frame `id` has arrived (kept or rejected): the loop waits a moment for it otherwise.
    pub fn seen(&self, id: u64) -> bool {
        self.pending.contains_key(&id) || self.rejected.contains(&id)
    }

    /// The R3DF of frame `id` arrived: its frame, if kept.
    pub fn take(&mut self, id: u64) -> Take<T> {
        if self.rejected.remove(&id) {
            return Take::Rejected;
        }
        let Some(v) = self.pending.remove(&id) else {
            self.unmatched += 1;
            return Take::Missing;
        };
        while self.pending.first_key_value().is_some_and(|(&k, _)| k < id) {
            self.pending.pop_first();
            self.unmatched += 1;
        }
        Take::Frame(v)
    }

    /// Frames waiting now.
    pub fn waiting(&self) -> usize {
        self.pending.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kept(inbox: &mut Inbox<&'static str>, id: u64, v: &'static str) {
        inbox.admit::<()>(id, Ok(v)).unwrap();
    }

    #[test]
    fn each_r3df_meets_its_own_frame() {
        let mut b = Inbox::new(4);
        kept(&mut b, 1, "one");
        kept(&mut b, 2, "two");
        assert!(b.seen(2) && !b.seen(3));
        assert_eq!(b.take(1), Take::Frame("one"));
        assert_eq!(b.take(2), Take::Frame("two"));
        assert_eq!((b.waiting(), b.unmatched), (0, 0));
    }

    #[test]
    fn a_newer_r3df_gives_up_the_older_frames() {
        let mut b = Inbox::new(8);
        for id in 1..=4 {
            kept(&mut b, id, "f");
        }
        // The fast encoder skipped frames 1 and 2: they will never get an R3DF.
        assert_eq!(b.take(3), Take::Frame("f"));
        assert_eq!((b.waiting(), b.unmatched), (1, 2));
        // A late R3DF of a given-up frame, and one of a frame that never came, are missing.
        assert_eq!(b.take(2), Take::Missing);
        assert_eq!(b.take(9), Take::Missing);
        assert_eq!(b.unmatched, 4);
        assert_eq!(b.take(4), Take::Frame("f"));
    }

    #[test]
    fn a_rejected_frame_s_r3df_is_skipped_once() {
        let mut b = Inbox::new(4);
        assert_eq!(
            b.admit(5, Err::<&str, _>("NaN proprio")),
            Err("NaN proprio")
        );
        assert!(b.seen(5));
        assert_eq!(b.take(5), Take::Rejected);
        // Counted once, as the rejection: a second R3DF of it is an unmatched one.
        assert_eq!(b.take(5), Take::Missing);
        assert_eq!(b.unmatched, 1);
    }

    #[test]
    fn a_full_inbox_pushes_out_its_oldest_frame() {
        let mut b = Inbox::new(2);
        kept(&mut b, 1, "a");
        kept(&mut b, 2, "b");
        kept(&mut b, 3, "c");
        assert_eq!((b.waiting(), b.unmatched), (2, 1));
        assert!(!b.seen(1));
        for id in 10..14 {
            let _ = b.admit(id, Err::<&str, _>(()));
        }
        // Rejected ids are bounded too: the oldest is forgotten.
        assert!(!b.seen(10) && b.seen(13));
        // A frame sent twice (a replayed id) keeps its newest read.
        kept(&mut b, 3, "c2");
        assert_eq!(b.take(3), Take::Frame("c2"));
    }
}
