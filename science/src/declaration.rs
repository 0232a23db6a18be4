//! The declaration rule shared by every report: the target is declared present at the
//! first scan whose presence probability exceeds a threshold (SPEC section 3).

/// The default declaration threshold of the paper.
pub const DEFAULT_DECLARATION_THRESHOLD: f64 = 0.5;

/// The first scan whose presence probability is strictly above `threshold`, or `None` when
/// no scan is. `presence` yields `(scan, presence probability)` in scan order.
pub fn declaration_scan<I>(presence: I, threshold: f64) -> Option<u64>
where
    I: IntoIterator<Item = (u64, f64)>,
{
    presence
        .into_iter()
        .find(|&(_, q)| q > threshold)
        .map(|(scan, _)| scan)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_scan_strictly_above_threshold() {
        let series = [(1, 0.5), (2, 0.3), (3, 0.5), (4, 0.51), (5, 0.9)];
        assert_eq!(declaration_scan(series, 0.5), Some(4));
        assert_eq!(declaration_scan(series, 0.95), None);
        assert_eq!(declaration_scan(series, 0.0), Some(1));
        assert_eq!(declaration_scan(std::iter::empty(), 0.5), None);
    }
}
