//! Detection probability P_D(target, receiver, source): the interface through which the
//! acoustic model reaches the filter and the planner, and two simple models for tests and
//! benchmarks.
//!
//! **Source legs.** Of P_D's two legs, the source's (target to source) does not depend on
//! the receiver. A caller that scores the same targets against many receivers (the planner:
//! every arc's pose against the same predicted particles) takes each target's
//! [`SourceLeg`] once and asks for P_D with it; a model that has nothing to keep of the leg
//! falls back to [`DetectionModel::detection_probability`]. Both ways give the same bits.
//! For many targets at once the legs are kept column by column ([`SourceLegs`]), so that a
//! model's batched P_D ([`DetectionModel::detection_probabilities`]) runs down contiguous
//! columns in loops the compiler vectorises.

use serde::{Deserialize, Serialize};

use crate::config::{positive, probability, ConfigError};
use crate::geometry::Vec2;
use crate::sensor::Receiver;
use crate::target::{position, State};

/// The probability that a target in `target` gives a contact at `receiver` when `source`
/// pings. Called for every particle and receiver at every scan, and by the planner for
/// every candidate position: implementations must be cheap and must not allocate.
pub trait DetectionModel: Send + Sync {
    fn detection_probability(&self, target: &State, receiver: &Receiver, source: Vec2) -> f64;

    /// How much longer than the direct path from source to receiver a bistatic range must
    /// be for the receiver to hear anything: below |p - s| + this, the direct blast blanks
    /// it and P_D is 0. Clutter is drawn, and its density taken, only beyond it. 0 for a
    /// model without a direct blast.
    fn blanking_m(&self) -> f64 {
        0.0
    }

    /// What this model keeps of the source leg of a target at `target`.
    fn source_leg(&self, target: &State, source: Vec2) -> SourceLeg {
        SourceLeg::new(target, source)
    }

    /// P_D from a leg of [`Self::source_leg`] for the same `source`: the same bits as
    /// [`Self::detection_probability`] of the leg's target.
    fn detection_probability_with_leg(
        &self,
        leg: &SourceLeg,
        receiver: &Receiver,
        source: Vec2,
    ) -> f64 {
        self.detection_probability(&leg.target, receiver, source)
    }

    /// The P_D of every target, receiver and source, if the model's is one number: a
    /// caller may then skip the source legs ([`ConstantDetection`]).
    fn constant_probability(&self) -> Option<f64> {
        None
    }

    /// The source legs of many targets, in order, as columns.
    fn source_legs(&self, targets: &[State], source: Vec2) -> SourceLegs {
        let mut legs = SourceLegs::with_capacity(targets.len());
        for target in targets {
            legs.push(self.source_leg(target, source));
        }
        legs
    }

    /// P_D of every leg's target for one receiver, into `out` (cleared first), in order:
    /// the dispatch and whatever depends on the receiver alone done once, not per target.
    /// The same bits as [`Self::detection_probability_with_leg`] of each leg.
    fn detection_probabilities(
        &self,
        legs: &SourceLegs,
        receiver: &Receiver,
        source: Vec2,
        out: &mut Vec<f64>,
    ) {
        out.clear();
        out.extend(
            (0..legs.len())
                .map(|j| self.detection_probability_with_leg(&legs.get(j), receiver, source)),
        );
    }
}

/// A target and what P_D needs of its leg to the source, whatever the receiver.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SourceLeg {
    pub target: State,
    /// The source the leg runs to.
    pub source: Vec2,
    /// source - target.
    pub to_source: Vec2,
    /// |source - target|, m.
    pub range_m: f64,
    /// The model's range functions of this leg where it tabulates them (the tabulated
    /// sonar's r^2 I(r) and r K(r)); `None` where it has none or the leg is off its table.
    pub terms: Option<(f64, f64)>,
}

impl SourceLeg {
    /// The leg with no model terms.
    #[inline]
    pub fn new(target: &State, source: Vec2) -> Self {
        let to_source = source - position(target);
        Self {
            target: *target,
            source,
            to_source,
            range_m: to_source.norm(),
            terms: None,
        }
    }
}

/// The source legs of many targets, column by column (structure of arrays): a batched P_D
/// reads each column contiguously, and the compiler can vectorise over the targets.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SourceLegs {
    pub(crate) targets: Vec<State>,
    /// The targets' positions.
    pub(crate) x: Vec<f64>,
    pub(crate) y: Vec<f64>,
    /// source - target.
    pub(crate) to_source_x: Vec<f64>,
    pub(crate) to_source_y: Vec<f64>,
    /// |source - target|, m.
    pub(crate) range_m: Vec<f64>,
    /// The model's range functions ([`SourceLeg::terms`]), 0 where a leg has none.
    pub(crate) intensity: Vec<f64>,
    pub(crate) kernel: Vec<f64>,
    /// Whether the leg has the model's terms.
    pub(crate) tabulated: Vec<bool>,
    /// The source of the last leg pushed (every leg of a batch runs to the same source).
    pub(crate) source: Vec2,
}

impl SourceLegs {
    pub fn with_capacity(capacity: usize) -> Self {
        Self {
            targets: Vec::with_capacity(capacity),
            x: Vec::with_capacity(capacity),
            y: Vec::with_capacity(capacity),
            to_source_x: Vec::with_capacity(capacity),
            to_source_y: Vec::with_capacity(capacity),
            range_m: Vec::with_capacity(capacity),
            intensity: Vec::with_capacity(capacity),
            kernel: Vec::with_capacity(capacity),
            tabulated: Vec::with_capacity(capacity),
            source: Vec2::zeros(),
        }
    }

    /// The legs of `targets` to `source`, as [`SourceLeg::new`] makes each, with the model's
    /// `terms` of each leg's range ([`SourceLeg::terms`]): the same columns as pushing the
    /// legs one by one, built a column at a time (a loop per column, no per-leg growth
    /// checks), which is what the filter and the planner take every scan.
    pub fn from_targets(
        targets: &[State],
        source: Vec2,
        terms: impl Fn(f64) -> Option<(f64, f64)>,
    ) -> Self {
        let x: Vec<f64> = targets.iter().map(|t| position(t).x).collect();
        let y: Vec<f64> = targets.iter().map(|t| position(t).y).collect();
        // As `SourceLeg::new`: source - position, and nalgebra's norm of it.
        let to_source_x: Vec<f64> = x.iter().map(|&x| source.x - x).collect();
        let to_source_y: Vec<f64> = y.iter().map(|&y| source.y - y).collect();
        let range_m: Vec<f64> = to_source_x
            .iter()
            .zip(&to_source_y)
            .map(|(&u, &v)| Vec2::new(u, v).norm())
            .collect();
        let n = targets.len();
        let mut intensity = vec![0.0; n];
        let mut kernel = vec![0.0; n];
        let mut tabulated = vec![false; n];
        for (j, &range_m) in range_m.iter().enumerate() {
            if let Some((i, k)) = terms(range_m) {
                intensity[j] = i;
                kernel[j] = k;
                tabulated[j] = true;
            }
        }
        Self {
            targets: targets.to_vec(),
            x,
            y,
            to_source_x,
            to_source_y,
            range_m,
            intensity,
            kernel,
            tabulated,
            source,
        }
    }

    pub fn push(&mut self, leg: SourceLeg) {
        let p = position(&leg.target);
        self.targets.push(leg.target);
        self.x.push(p.x);
        self.y.push(p.y);
        self.to_source_x.push(leg.to_source.x);
        self.to_source_y.push(leg.to_source.y);
        self.range_m.push(leg.range_m);
        let (intensity, kernel) = leg.terms.unwrap_or((0.0, 0.0));
        self.intensity.push(intensity);
        self.kernel.push(kernel);
        self.tabulated.push(leg.terms.is_some());
        self.source = leg.source;
    }

    pub fn len(&self) -> usize {
        self.targets.len()
    }

    pub fn is_empty(&self) -> bool {
        self.targets.is_empty()
    }

    /// The `j`-th leg as pushed.
    pub fn get(&self, j: usize) -> SourceLeg {
        SourceLeg {
            target: self.targets[j],
            source: self.source,
            to_source: Vec2::new(self.to_source_x[j], self.to_source_y[j]),
            range_m: self.range_m[j],
            terms: self.tabulated[j].then(|| (self.intensity[j], self.kernel[j])),
        }
    }

    pub fn targets(&self) -> &[State] {
        &self.targets
    }
}

impl<D: DetectionModel + ?Sized> DetectionModel for &D {
    fn detection_probability(&self, target: &State, receiver: &Receiver, source: Vec2) -> f64 {
        (**self).detection_probability(target, receiver, source)
    }

    fn blanking_m(&self) -> f64 {
        (**self).blanking_m()
    }

    fn source_leg(&self, target: &State, source: Vec2) -> SourceLeg {
        (**self).source_leg(target, source)
    }

    fn detection_probability_with_leg(
        &self,
        leg: &SourceLeg,
        receiver: &Receiver,
        source: Vec2,
    ) -> f64 {
        (**self).detection_probability_with_leg(leg, receiver, source)
    }

    fn constant_probability(&self) -> Option<f64> {
        (**self).constant_probability()
    }

    fn source_legs(&self, targets: &[State], source: Vec2) -> SourceLegs {
        (**self).source_legs(targets, source)
    }

    fn detection_probabilities(
        &self,
        legs: &SourceLegs,
        receiver: &Receiver,
        source: Vec2,
        out: &mut Vec<f64>,
    ) {
        (**self).detection_probabilities(legs, receiver, source, out)
    }
}

/// A model's P_D made safe to use: clamped to [0, 1], and 0 where it is not a number, so
/// that one bad evaluation cannot poison a whole posterior. Debug builds stop on it instead.
#[inline]
pub fn sanitized_probability(pd: f64) -> f64 {
    debug_assert!(
        (0.0..=1.0).contains(&pd),
        "a detection model gave P_D = {pd}"
    );
    if pd.is_nan() {
        0.0
    } else {
        pd.clamp(0.0, 1.0)
    }
}

/// The same P_D everywhere.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConstantDetection {
    pub probability: f64,
}

impl ConstantDetection {
    pub fn new(probability: f64) -> Result<Self, ConfigError> {
        probability_field(probability)?;
        Ok(Self { probability })
    }
}

fn probability_field(value: f64) -> Result<(), ConfigError> {
    probability("probability", value)
}

impl DetectionModel for ConstantDetection {
    #[inline]
    fn detection_probability(&self, _: &State, _: &Receiver, _: Vec2) -> f64 {
        self.probability
    }

    fn constant_probability(&self) -> Option<f64> {
        Some(self.probability)
    }
}

/// P_D falling off with range, for studies that need geometry but no acoustics:
/// P_D = max / (1 + (r / r50)^slope), with r = sqrt(|x - s| |x - p|) the geometric mean of
/// the two legs (the sonar equation depends on their product), so P_D = max / 2 at r = r50.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RangeDetection {
    /// P_D at zero range.
    pub max_probability: f64,
    /// The geometric-mean range at which P_D is half its maximum, metres.
    pub half_range_m: f64,
    /// How sharply P_D falls around `half_range_m`.
    pub slope: f64,
}

impl RangeDetection {
    pub fn validate(&self) -> Result<(), ConfigError> {
        probability("max_probability", self.max_probability)?;
        positive("half_range_m", self.half_range_m)?;
        positive("slope", self.slope)?;
        Ok(())
    }
}

impl DetectionModel for RangeDetection {
    #[inline]
    fn detection_probability(&self, target: &State, receiver: &Receiver, source: Vec2) -> f64 {
        let p = position(target);
        let product = (p - source).norm() * (p - receiver.position).norm();
        // (sqrt(product) / r50)^slope without the square root.
        let ratio = (product / (self.half_range_m * self.half_range_m)).powf(0.5 * self.slope);
        self.max_probability / (1.0 + ratio)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sensor::ArrayKind;

    fn receiver_at(x: f64, y: f64) -> Receiver {
        Receiver {
            position: Vec2::new(x, y),
            heading_rad: 0.0,
            kind: ArrayKind::TowedLine,
        }
    }

    #[test]
    fn range_model_halves_at_the_half_range_and_decreases() {
        let model = RangeDetection {
            max_probability: 0.9,
            half_range_m: 2000.0,
            slope: 4.0,
        };
        model.validate().unwrap();
        let source = Vec2::new(0.0, 0.0);
        let receiver = receiver_at(0.0, 0.0);
        let at =
            |r: f64| model.detection_probability(&State::new(r, 0.0, 0.0, 0.0), &receiver, source);
        assert!((at(2000.0) - 0.45).abs() < 1e-12);
        assert!((at(0.0) - 0.9).abs() < 1e-12);
        let mut last = at(0.0);
        for i in 1..100 {
            let p = at(i as f64 * 100.0);
            assert!(p < last && p > 0.0);
            last = p;
        }
    }

    #[test]
    fn range_model_is_symmetric_in_source_and_receiver() {
        let model = RangeDetection {
            max_probability: 1.0,
            half_range_m: 1500.0,
            slope: 3.0,
        };
        let target = State::new(700.0, 0.0, -300.0, 0.0);
        let a = Vec2::new(100.0, 50.0);
        let b = Vec2::new(-900.0, 400.0);
        let forward = model.detection_probability(&target, &receiver_at(a.x, a.y), b);
        let swapped = model.detection_probability(&target, &receiver_at(b.x, b.y), a);
        assert!((forward - swapped).abs() < 1e-15);
    }

    #[test]
    fn constant_model_rejects_non_probabilities() {
        assert!(ConstantDetection::new(1.2).is_err());
        assert!(ConstantDetection::new(f64::NAN).is_err());
        assert_eq!(ConstantDetection::new(0.3).unwrap().probability, 0.3);
    }
}
