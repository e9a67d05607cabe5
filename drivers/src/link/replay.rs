//! 64-packet sliding anti-replay window (RFC 4303 Appendix A2 / RFC 6479 bitmap).
//!
//! [`ReplayWindow::check`] does not change state; [`ReplayWindow::accept`] moves the window and
//! must only be called after the packet's tag verified, so a forged packet cannot advance it.

/// Window size in packets.
pub const WINDOW: u64 = 64;

/// Tracks the highest accepted sequence number and which of the 63 below it were seen.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ReplayWindow {
    top: Option<u64>,
    /// Bit `i` set: `top - i` was accepted.
    seen: u64,
}

impl ReplayWindow {
    /// An empty window.
    #[must_use]
    pub const fn new() -> Self {
        Self { top: None, seen: 0 }
    }

    /// `true` if `seq` would be accepted: newer than the top, or inside the window and unseen.
    #[must_use]
    pub const fn check(&self, seq: u64) -> bool {
        match self.top {
            None => true,
            Some(top) if seq > top => true,
            Some(top) => {
                let back = top - seq;
                back < WINDOW && self.seen & (1 << back) == 0
            }
        }
    }

    /// Records `seq` as accepted (after [`ReplayWindow::check`] and tag verification).
    pub fn accept(&mut self, seq: u64) {
        match self.top {
            None => {
                self.top = Some(seq);
                self.seen = 1;
            }
            Some(top) if seq > top => {
                let shift = seq - top;
                self.seen = if shift >= WINDOW {
                    0
                } else {
                    self.seen << shift
                };
                self.seen |= 1;
                self.top = Some(seq);
            }
            Some(top) => {
                let back = top - seq;
                if back < WINDOW {
                    self.seen |= 1 << back;
                }
            }
        }
    }

    /// Highest accepted sequence number.
    #[must_use]
    pub const fn top(&self) -> Option<u64> {
        self.top
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accepts_reordering_inside_the_window_and_nothing_twice() {
        let mut w = ReplayWindow::new();
        for s in [10, 12, 11, 5] {
            assert!(w.check(s), "{s}");
            w.accept(s);
        }
        for s in [10, 11, 12, 5] {
            assert!(!w.check(s), "{s} replayed");
        }
        assert!(w.check(9));
        // top 12: 12 - 63 = -51, so everything down to 0 is in the window; jump to 100.
        w.accept(100);
        // 100 - 64 = 36 is just outside, 37 inside.
        assert!(!w.check(36));
        assert!(w.check(37));
        assert!(!w.check(12));
        // A jump of more than 64 clears the bitmap.
        w.accept(1000);
        assert!(w.check(999) && !w.check(1000) && !w.check(936));
        assert_eq!(w.top(), Some(1000));
    }

    proptest::proptest! {
        #[test]
        fn never_accepts_a_duplicate(seqs in proptest::collection::vec(0u64..200, 1..300)) {
            let mut w = ReplayWindow::new();
            let mut accepted = std::collections::HashSet::new();
            for s in seqs {
                if w.check(s) {
                    proptest::prop_assert!(accepted.insert(s), "accepted {} twice", s);
                    w.accept(s);
                }
            }
        }
    }
}
