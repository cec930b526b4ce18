//! ARKit's 52 blendshape names in Live Link Face's column order, their PascalCase CSV form, the
//! 9 head and eye rotation curves of Live Link Face's CSV, and how each name is made from the
//! ICT face model's `_L`/`_R` expression shapes.

/// ARKit's 52 blendshapes, camelCase, in Live Link Face's CSV column order (the one order used in
/// every output; see `docs/formats.md`).
pub const ARKIT_NAMES: [&str; 52] = [
    "eyeBlinkLeft",
    "eyeLookDownLeft",
    "eyeLookInLeft",
    "eyeLookOutLeft",
    "eyeLookUpLeft",
    "eyeSquintLeft",
    "eyeWideLeft",
    "eyeBlinkRight",
    "eyeLookDownRight",
    "eyeLookInRight",
    "eyeLookOutRight",
    "eyeLookUpRight",
    "eyeSquintRight",
    "eyeWideRight",
    "jawForward",
    "jawRight",
    "jawLeft",
    "jawOpen",
    "mouthClose",
    "mouthFunnel",
    "mouthPucker",
    "mouthRight",
    "mouthLeft",
    "mouthSmileLeft",
    "mouthSmileRight",
    "mouthFrownLeft",
    "mouthFrownRight",
    "mouthDimpleLeft",
    "mouthDimpleRight",
    "mouthStretchLeft",
    "mouthStretchRight",
    "mouthRollLower",
    "mouthRollUpper",
    "mouthShrugLower",
    "mouthShrugUpper",
    "mouthPressLeft",
    "mouthPressRight",
    "mouthLowerDownLeft",
    "mouthLowerDownRight",
    "mouthUpperUpLeft",
    "mouthUpperUpRight",
    "browDownLeft",
    "browDownRight",
    "browInnerUp",
    "browOuterUpLeft",
    "browOuterUpRight",
    "cheekPuff",
    "cheekSquintLeft",
    "cheekSquintRight",
    "noseSneerLeft",
    "noseSneerRight",
    "tongueOut",
];

/// Number of ARKit blendshapes.
pub const ARKIT_COUNT: usize = ARKIT_NAMES.len();

/// The head and eye rotations that follow the 52 weights in Live Link Face's CSV.
pub const LIVE_LINK_ROTATIONS: [&str; 9] = [
    "HeadYaw",
    "HeadPitch",
    "HeadRoll",
    "LeftEyeYaw",
    "LeftEyePitch",
    "LeftEyeRoll",
    "RightEyeYaw",
    "RightEyePitch",
    "RightEyeRoll",
];

/// Live Link Face's `BlendShapeCount`: the 52 weights and the 9 rotations.
pub const LIVE_LINK_CURVE_COUNT: usize = ARKIT_COUNT + LIVE_LINK_ROTATIONS.len();

/// ICT expression shapes that have no ARKit name and are left out of the solve.
pub const ICT_WITHOUT_ARKIT: [&str; 2] = ["cheekRaiser_L", "cheekRaiser_R"];

/// A camelCase ARKit name in Live Link Face's PascalCase (`eyeBlinkLeft` -> `EyeBlinkLeft`).
pub fn pascal_case(name: &str) -> String {
    let mut chars = name.chars();
    match chars.next() {
        Some(first) => first.to_ascii_uppercase().to_string() + chars.as_str(),
        None => String::new(),
    }
}

/// The ICT shape names that make the ARKit shape `arkit`, looked up in `ict_names`: the same
/// name (`jawOpen`, `mouthLeft`), the one side (`eyeBlinkLeft` is `eyeBlink_L`), or both sides
/// summed where ARKit has one side-less shape for ICT's two (`browInnerUp`, `cheekPuff`); empty
/// where ICT has no such shape (`tongueOut`).
pub fn ict_sources(arkit: &str, ict_names: &[String]) -> Vec<usize> {
    let find = |name: &str| ict_names.iter().position(|n| n == name);
    if let Some(i) = find(arkit) {
        return vec![i];
    }
    for (suffix, side) in [("Left", "_L"), ("Right", "_R")] {
        if let Some(stem) = arkit.strip_suffix(suffix) {
            return find(&format!("{stem}{side}")).into_iter().collect();
        }
    }
    ["_L", "_R"]
        .iter()
        .filter_map(|side| find(&format!("{arkit}{side}")))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The ICT Face Model Light's 55 expression names, in its order.
    pub(crate) fn ict_names() -> Vec<String> {
        [
            "browDown_L",
            "browDown_R",
            "browInnerUp_L",
            "browInnerUp_R",
            "browOuterUp_L",
            "browOuterUp_R",
            "cheekPuff_L",
            "cheekPuff_R",
            "cheekRaiser_L",
            "cheekRaiser_R",
            "cheekSquint_L",
            "cheekSquint_R",
            "eyeBlink_L",
            "eyeBlink_R",
            "eyeLookDown_L",
            "eyeLookDown_R",
            "eyeLookIn_L",
            "eyeLookIn_R",
            "eyeLookOut_L",
            "eyeLookOut_R",
            "eyeLookUp_L",
            "eyeLookUp_R",
            "eyeSquint_L",
            "eyeSquint_R",
            "eyeWide_L",
            "eyeWide_R",
            "jawForward",
            "jawLeft",
            "jawOpen",
            "jawRight",
            "mouthClose",
            "mouthDimple_L",
            "mouthDimple_R",
            "mouthFrown_L",
            "mouthFrown_R",
            "mouthFunnel",
            "mouthLeft",
            "mouthLowerDown_L",
            "mouthLowerDown_R",
            "mouthPress_L",
            "mouthPress_R",
            "mouthPucker",
            "mouthRight",
            "mouthRollLower",
            "mouthRollUpper",
            "mouthShrugLower",
            "mouthShrugUpper",
            "mouthSmile_L",
            "mouthSmile_R",
            "mouthStretch_L",
            "mouthStretch_R",
            "mouthUpperUp_L",
            "mouthUpperUp_R",
            "noseSneer_L",
            "noseSneer_R",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect()
    }

    #[test]
    fn names_are_unique_and_pascal_case_matches_live_link() {
        let mut sorted = ARKIT_NAMES.to_vec();
        sorted.sort_unstable();
        sorted.dedup();
        assert_eq!(sorted.len(), 52);
        assert_eq!(pascal_case("eyeBlinkLeft"), "EyeBlinkLeft");
        assert_eq!(pascal_case(ARKIT_NAMES[51]), "TongueOut");
        assert_eq!(LIVE_LINK_CURVE_COUNT, 61);
    }

    #[test]
    fn every_ict_shape_but_cheek_raiser_is_used_once() {
        let ict = ict_names();
        let sources: Vec<Vec<usize>> = ARKIT_NAMES.iter().map(|a| ict_sources(a, &ict)).collect();
        let name = |i: usize| ict[i].as_str();
        let of = |a: &str| {
            let k = ARKIT_NAMES.iter().position(|n| *n == a).unwrap();
            sources[k].iter().map(|&i| name(i)).collect::<Vec<_>>()
        };
        assert_eq!(of("browInnerUp"), ["browInnerUp_L", "browInnerUp_R"]);
        assert_eq!(of("cheekPuff"), ["cheekPuff_L", "cheekPuff_R"]);
        assert_eq!(of("eyeBlinkLeft"), ["eyeBlink_L"]);
        assert_eq!(of("mouthLeft"), ["mouthLeft"]);
        assert_eq!(of("jawRight"), ["jawRight"]);
        assert!(of("tongueOut").is_empty());
        let mut used: Vec<usize> = sources.iter().flatten().copied().collect();
        used.sort_unstable();
        let before = used.len();
        used.dedup();
        assert_eq!(used.len(), before, "an ICT shape feeds two ARKit shapes");
        let unused: Vec<&str> = (0..ict.len())
            .filter(|i| !used.contains(i))
            .map(name)
            .collect();
        assert_eq!(unused, ICT_WITHOUT_ARKIT);
    }
}
