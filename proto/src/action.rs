//! The action space of the paper's appendix table "Definition of action primitives".
//!
//! Every action is an 8-dim vector. The numbers inside the vectors are codes, not
//! magnitudes (15 means a 30 degree turn, 2 and 5 mean 3 m): the motion each
//! primitive executes is given by [`Primitive::motion`].
//!
//! Decoding (paper, Problem Formulation): floor every component of the model's
//! continuous vector; if the integer vector equals a row of the table, that
//! primitive is executed, otherwise Stop, recorded as *invalid* so that an
//! unmatched vector is never a silent stop. OpenFly's own code rounds instead of
//! flooring; we follow the paper.
//!
//! Because `floor` is discontinuous at integers, a regression target that sits
//! exactly on a code (say 3.0) decodes wrongly as soon as the prediction is a hair
//! low (2.9999 -> 2). Training targets therefore use [`Primitive::centred_vector`],
//! the code plus 0.5 in every component: the middle of the floor cell, so an
//! error of up to +-0.5 per component still decodes to the right primitive.

use crate::v1::ActionPrimitive;

/// Components of an action vector.
pub const ACTION_DIM: usize = 8;
/// Rows of the action table.
pub const NUM_PRIMITIVES: usize = 10;

/// One of the 10 navigation primitives. The discriminant is the table index
/// and equals the `ActionPrimitive` proto enum value.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Primitive {
    Stop = 0,
    Forward3m = 1,
    TurnLeft30 = 2,
    TurnRight30 = 3,
    Up3m = 4,
    Down3m = 5,
    Left3m = 6,
    Right3m = 7,
    Forward6m = 8,
    Forward9m = 9,
}

/// The physical motion a primitive executes (OpenFly's semantics, world frame z up).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Motion {
    /// End the episode where the UAV is.
    Stop,
    /// Translate along the current heading by this many metres.
    Forward(f64),
    /// Change yaw by this many degrees; positive is counter-clockwise seen from
    /// above (a left turn).
    Yaw(f64),
    /// Translate along world z by this many metres (positive is up).
    Vertical(f64),
    /// Translate perpendicular to the heading by this many metres; positive is
    /// to the body's left.
    Lateral(f64),
}

impl Primitive {
    /// All primitives in table order.
    pub const ALL: [Primitive; NUM_PRIMITIVES] = [
        Primitive::Stop,
        Primitive::Forward3m,
        Primitive::TurnLeft30,
        Primitive::TurnRight30,
        Primitive::Up3m,
        Primitive::Down3m,
        Primitive::Left3m,
        Primitive::Right3m,
        Primitive::Forward6m,
        Primitive::Forward9m,
    ];

    /// The table index (0..10).
    pub fn index(self) -> usize {
        self as usize
    }

    /// The primitive at a table index, if there is one.
    pub fn from_index(index: usize) -> Option<Primitive> {
        Self::ALL.get(index).copied()
    }

    /// The integer code vector of the table row.
    pub fn code(self) -> [i32; ACTION_DIM] {
        let mut v = [0; ACTION_DIM];
        match self {
            Primitive::Stop => v[0] = 1,
            Primitive::Forward3m => v[1] = 3,
            Primitive::TurnLeft30 => v[2] = 15,
            Primitive::TurnRight30 => v[3] = 15,
            Primitive::Up3m => v[4] = 2,
            Primitive::Down3m => v[5] = 2,
            Primitive::Left3m => v[6] = 5,
            Primitive::Right3m => v[7] = 5,
            Primitive::Forward6m => v[1] = 6,
            Primitive::Forward9m => v[1] = 9,
        }
        v
    }

    /// The code vector as floats, exactly the table row.
    pub fn vector(self) -> [f32; ACTION_DIM] {
        self.code().map(|c| c as f32)
    }

    /// The code vector plus 0.5 per component: the centre of the floor cell that
    /// decodes to this primitive. Use it as the regression target.
    pub fn centred_vector(self) -> [f32; ACTION_DIM] {
        self.code().map(|c| c as f32 + 0.5)
    }

    /// The physical motion this primitive executes.
    pub fn motion(self) -> Motion {
        match self {
            Primitive::Stop => Motion::Stop,
            Primitive::Forward3m => Motion::Forward(3.0),
            Primitive::Forward6m => Motion::Forward(6.0),
            Primitive::Forward9m => Motion::Forward(9.0),
            Primitive::TurnLeft30 => Motion::Yaw(30.0),
            Primitive::TurnRight30 => Motion::Yaw(-30.0),
            Primitive::Up3m => Motion::Vertical(3.0),
            Primitive::Down3m => Motion::Vertical(-3.0),
            Primitive::Left3m => Motion::Lateral(3.0),
            Primitive::Right3m => Motion::Lateral(-3.0),
        }
    }

    /// The description column of the paper's table.
    pub fn description(self) -> &'static str {
        match self {
            Primitive::Stop => "Stop",
            Primitive::Forward3m => "Move forward 3 m",
            Primitive::TurnLeft30 => "Turn left 30 deg",
            Primitive::TurnRight30 => "Turn right 30 deg",
            Primitive::Up3m => "Move up 3 m",
            Primitive::Down3m => "Move down 3 m",
            Primitive::Left3m => "Move left 3 m",
            Primitive::Right3m => "Move right 3 m",
            Primitive::Forward6m => "Move forward 6 m",
            Primitive::Forward9m => "Move forward 9 m",
        }
    }

    /// A short stable name (`stop`, `forward_3m`, ...), as used in JSON files.
    pub fn name(self) -> &'static str {
        match self {
            Primitive::Stop => "stop",
            Primitive::Forward3m => "forward_3m",
            Primitive::TurnLeft30 => "turn_left_30",
            Primitive::TurnRight30 => "turn_right_30",
            Primitive::Up3m => "up_3m",
            Primitive::Down3m => "down_3m",
            Primitive::Left3m => "left_3m",
            Primitive::Right3m => "right_3m",
            Primitive::Forward6m => "forward_6m",
            Primitive::Forward9m => "forward_9m",
        }
    }
}

impl std::fmt::Display for Primitive {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl From<Primitive> for ActionPrimitive {
    fn from(p: Primitive) -> Self {
        match p {
            Primitive::Stop => ActionPrimitive::Stop,
            Primitive::Forward3m => ActionPrimitive::Forward3m,
            Primitive::TurnLeft30 => ActionPrimitive::TurnLeft30,
            Primitive::TurnRight30 => ActionPrimitive::TurnRight30,
            Primitive::Up3m => ActionPrimitive::Up3m,
            Primitive::Down3m => ActionPrimitive::Down3m,
            Primitive::Left3m => ActionPrimitive::Left3m,
            Primitive::Right3m => ActionPrimitive::Right3m,
            Primitive::Forward6m => ActionPrimitive::Forward6m,
            Primitive::Forward9m => ActionPrimitive::Forward9m,
        }
    }
}

impl From<ActionPrimitive> for Primitive {
    fn from(p: ActionPrimitive) -> Self {
        match p {
            ActionPrimitive::Stop => Primitive::Stop,
            ActionPrimitive::Forward3m => Primitive::Forward3m,
            ActionPrimitive::TurnLeft30 => Primitive::TurnLeft30,
            ActionPrimitive::TurnRight30 => Primitive::TurnRight30,
            ActionPrimitive::Up3m => Primitive::Up3m,
            ActionPrimitive::Down3m => Primitive::Down3m,
            ActionPrimitive::Left3m => Primitive::Left3m,
            ActionPrimitive::Right3m => Primitive::Right3m,
            ActionPrimitive::Forward6m => Primitive::Forward6m,
            ActionPrimitive::Forward9m => Primitive::Forward9m,
        }
    }
}

/// Why a proto enum value could not be turned into a [`Primitive`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct UnknownPrimitive(pub i32);

impl std::fmt::Display for UnknownPrimitive {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "unknown action primitive value {} (expected 0..{})", self.0, NUM_PRIMITIVES)
    }
}

impl std::error::Error for UnknownPrimitive {}

impl TryFrom<i32> for Primitive {
    type Error = UnknownPrimitive;
    /// From the raw value of a proto `ActionPrimitive` field.
    fn try_from(value: i32) -> Result<Self, Self::Error> {
        ActionPrimitive::try_from(value).map(Primitive::from).map_err(|_| UnknownPrimitive(value))
    }
}

/// The result of decoding a continuous action vector.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DecodedAction {
    /// The primitive to execute (Stop when `valid` is false).
    pub primitive: Primitive,
    /// False when the floored vector matched no row of the table, had the wrong
    /// length, or held a NaN or infinite component.
    pub valid: bool,
}

impl DecodedAction {
    const INVALID: DecodedAction = DecodedAction { primitive: Primitive::Stop, valid: false };
}

/// Decode a continuous action vector with the paper's rule: floor every
/// component, match a table row exactly, otherwise an invalid Stop.
/// Never panics: wrong lengths and non-finite components decode to an invalid Stop.
pub fn decode_action(vector: &[f32]) -> DecodedAction {
    if vector.len() != ACTION_DIM || vector.iter().any(|x| !x.is_finite()) {
        return DecodedAction::INVALID;
    }
    // Finite f32 floors are exact in f64; anything outside i32 range matches no row.
    let mut floored = [0i64; ACTION_DIM];
    for (slot, x) in floored.iter_mut().zip(vector) {
        *slot = (*x as f64).floor() as i64;
    }
    Primitive::ALL
        .iter()
        .find(|p| p.code().iter().zip(&floored).all(|(c, f)| i64::from(*c) == *f))
        .map(|&primitive| DecodedAction { primitive, valid: true })
        .unwrap_or(DecodedAction::INVALID)
}

#[cfg(test)]
mod tests {
    use super::*;

    const TABLE: [(usize, [i32; 8], &str); 10] = [
        (0, [1, 0, 0, 0, 0, 0, 0, 0], "Stop"),
        (1, [0, 3, 0, 0, 0, 0, 0, 0], "Move forward 3 m"),
        (2, [0, 0, 15, 0, 0, 0, 0, 0], "Turn left 30 deg"),
        (3, [0, 0, 0, 15, 0, 0, 0, 0], "Turn right 30 deg"),
        (4, [0, 0, 0, 0, 2, 0, 0, 0], "Move up 3 m"),
        (5, [0, 0, 0, 0, 0, 2, 0, 0], "Move down 3 m"),
        (6, [0, 0, 0, 0, 0, 0, 5, 0], "Move left 3 m"),
        (7, [0, 0, 0, 0, 0, 0, 0, 5], "Move right 3 m"),
        (8, [0, 6, 0, 0, 0, 0, 0, 0], "Move forward 6 m"),
        (9, [0, 9, 0, 0, 0, 0, 0, 0], "Move forward 9 m"),
    ];

    #[test]
    fn table_matches_the_paper_row_by_row() {
        for (index, code, description) in TABLE {
            let p = Primitive::from_index(index).unwrap();
            assert_eq!(p.index(), index);
            assert_eq!(p.code(), code, "row {index}");
            assert_eq!(p.description(), description);
            assert_eq!(decode_action(&p.vector()), DecodedAction { primitive: p, valid: true });
        }
        assert_eq!(Primitive::from_index(10), None);
    }

    #[test]
    fn motions_follow_the_conventions() {
        assert_eq!(Primitive::Stop.motion(), Motion::Stop);
        assert_eq!(Primitive::Forward3m.motion(), Motion::Forward(3.0));
        assert_eq!(Primitive::Forward6m.motion(), Motion::Forward(6.0));
        assert_eq!(Primitive::Forward9m.motion(), Motion::Forward(9.0));
        assert_eq!(Primitive::TurnLeft30.motion(), Motion::Yaw(30.0));
        assert_eq!(Primitive::TurnRight30.motion(), Motion::Yaw(-30.0));
        assert_eq!(Primitive::Up3m.motion(), Motion::Vertical(3.0));
        assert_eq!(Primitive::Down3m.motion(), Motion::Vertical(-3.0));
        assert_eq!(Primitive::Left3m.motion(), Motion::Lateral(3.0));
        assert_eq!(Primitive::Right3m.motion(), Motion::Lateral(-3.0));
    }

    #[test]
    fn values_just_above_each_integer_floor_to_it() {
        for p in Primitive::ALL {
            let above = p.code().map(|c| (c as f32) + 0.999);
            assert_eq!(decode_action(&above), DecodedAction { primitive: p, valid: true }, "{p}");
            let tiny_above = p.code().map(|c| f32::from_bits((c as f32).to_bits() + 1).max(c as f32 + 1e-6));
            assert_eq!(decode_action(&tiny_above).primitive, p, "{p}");
            assert_eq!(decode_action(&p.centred_vector()), DecodedAction { primitive: p, valid: true });
        }
    }

    #[test]
    fn values_just_below_an_integer_floor_to_the_one_below() {
        for p in Primitive::ALL {
            for component in 0..ACTION_DIM {
                let mut v = p.vector();
                v[component] -= 1e-4;
                let decoded = decode_action(&v);
                // Lowering one component below its code breaks the match: no row
                // of the table differs from another by exactly one unit in one place.
                assert_eq!(decoded, DecodedAction { primitive: Primitive::Stop, valid: false }, "{p} component {component}");
            }
        }
    }

    #[test]
    fn near_misses_decode_to_invalid_stop() {
        // Forward 4 m is not a row.
        assert_eq!(decode_action(&[0.0, 4.2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]), DecodedAction::INVALID);
        // Two primitives at once.
        assert_eq!(decode_action(&[0.0, 3.0, 15.0, 0.0, 0.0, 0.0, 0.0, 0.0]), DecodedAction::INVALID);
        // All zeros is not Stop (Stop is [1, 0, ...]).
        assert_eq!(decode_action(&[0.0; 8]), DecodedAction::INVALID);
        // Huge values do not overflow.
        assert_eq!(decode_action(&[f32::MAX; 8]), DecodedAction::INVALID);
        assert_eq!(decode_action(&[f32::MIN; 8]), DecodedAction::INVALID);
    }

    #[test]
    fn non_finite_and_wrong_length_decode_to_invalid_stop() {
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            for component in 0..ACTION_DIM {
                let mut v = Primitive::Forward3m.vector();
                v[component] = bad;
                assert_eq!(decode_action(&v), DecodedAction::INVALID);
            }
        }
        assert_eq!(decode_action(&[]), DecodedAction::INVALID);
        assert_eq!(decode_action(&[1.0; 7]), DecodedAction::INVALID);
        assert_eq!(decode_action(&[1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]), DecodedAction::INVALID);
    }

    #[test]
    fn proto_enum_round_trips() {
        for p in Primitive::ALL {
            let wire: ActionPrimitive = p.into();
            assert_eq!(wire as i32, p.index() as i32);
            assert_eq!(Primitive::from(wire), p);
            assert_eq!(Primitive::try_from(wire as i32), Ok(p));
        }
        assert_eq!(Primitive::try_from(10), Err(UnknownPrimitive(10)));
        assert_eq!(Primitive::try_from(-1), Err(UnknownPrimitive(-1)));
    }

    #[test]
    fn names_are_unique() {
        let mut names: Vec<_> = Primitive::ALL.iter().map(|p| p.name()).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), NUM_PRIMITIVES);
    }
}
