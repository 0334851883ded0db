//! The object catalog and the holding poses.
//!
//! 26 household objects spanning PoseIt's 23 g – 236 g. Each has a grasp
//! width, a size, the offset of its centre of mass from the grasp point along
//! the gripper's approach axis (the nominal lever arm), a friction coefficient
//! with a per-episode spread (surface state, dust, where exactly the pads
//! land), a colour the cameras see, the shape of the surface the pads touch
//! ([`Surface`]: what the GelSight's contact patch looks like) and a softness
//! (how far the gripper's actual force falls short of its command on it).

/// A catalog object. Lengths in metres, mass in kilograms.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObjectSpec {
    pub name: &'static str,
    pub mass_kg: f64,
    /// Extent along the closing axis (what the gripper width measures).
    pub width_m: f64,
    /// Extent along the gripper's y axis.
    pub depth_m: f64,
    /// Extent along the approach axis.
    pub length_m: f64,
    /// Centre of mass beyond the grasp point along the approach axis.
    pub com_offset_m: f64,
    /// Median static friction coefficient against the gel pads.
    pub friction: f64,
    /// Log-normal sigma of the per-episode friction.
    pub friction_spread: f64,
    pub color: [u8; 3],
    /// The surface the pads close on.
    pub surface: Surface,
    /// 0 = rigid … 1 = as soft as a sponge: a force-controlled gripper's
    /// actual force on it falls short of the command (the fingers stop on a
    /// compliant surface before the force loop settles), see
    /// [`crate::physics::Hidden::draw`].
    pub softness: f64,
}

/// Shape of the surface under the pads: decides the contact geometry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Surface {
    /// A flat face: it fills the pad (up to the face's own extent) and the gel
    /// is pressed evenly, so the patch barely grows with force.
    Flat,
    /// A cylinder whose axis runs along the approach axis, radius in metres:
    /// Hertzian line contact, a strip whose half-width grows as √N.
    Cylinder(f64),
    /// A sphere, radius in metres: Hertzian point contact, a disc whose radius
    /// grows as N^(1/3).
    Sphere(f64),
}

const FLAT: Surface = Surface::Flat;
const fn cyl(radius_mm: f64) -> Surface {
    Surface::Cylinder(radius_mm / 1000.0)
}
const fn sphere(radius_mm: f64) -> Surface {
    Surface::Sphere(radius_mm / 1000.0)
}

#[allow(clippy::too_many_arguments)]
const fn obj(
    name: &'static str,
    mass_g: f64,
    width_mm: f64,
    depth_mm: f64,
    length_mm: f64,
    com_mm: f64,
    friction: f64,
    friction_spread: f64,
    color: [u8; 3],
    surface: Surface,
    softness: f64,
) -> ObjectSpec {
    ObjectSpec {
        name,
        mass_kg: mass_g / 1000.0,
        width_m: width_mm / 1000.0,
        depth_m: depth_mm / 1000.0,
        length_m: length_mm / 1000.0,
        com_offset_m: com_mm / 1000.0,
        friction,
        friction_spread,
        color,
        surface,
        softness,
    }
}

/// The 26 objects.
pub const OBJECTS: [ObjectSpec; 26] = [
    obj("airQualityMonitor", 180.0, 45.0, 70.0, 110.0, 40.0, 0.55, 0.15, [235, 235, 230], FLAT, 0.0),
    obj("mustardBottle", 236.0, 55.0, 80.0, 180.0, 55.0, 0.50, 0.20, [230, 200, 20], cyl(45.0), 0.15),
    obj("sprayBottle", 210.0, 50.0, 60.0, 200.0, 60.0, 0.45, 0.20, [40, 120, 220], cyl(30.0), 0.1),
    obj("tennisBall", 58.0, 65.0, 65.0, 65.0, 8.0, 0.90, 0.15, [200, 230, 40], sphere(32.5), 0.4),
    obj("woodenBlock", 95.0, 40.0, 40.0, 80.0, 25.0, 0.60, 0.15, [190, 140, 80], FLAT, 0.0),
    obj("plasticCup", 23.0, 60.0, 60.0, 90.0, 30.0, 0.40, 0.25, [220, 60, 60], cyl(30.0), 0.35),
    obj("glassesCase", 70.0, 35.0, 60.0, 150.0, 45.0, 0.55, 0.15, [30, 30, 30], cyl(60.0), 0.05),
    obj("tvRemote", 110.0, 25.0, 50.0, 180.0, 65.0, 0.65, 0.15, [60, 60, 70], FLAT, 0.0),
    obj("soapBar", 120.0, 30.0, 60.0, 90.0, 20.0, 0.30, 0.30, [240, 180, 200], cyl(40.0), 0.05),
    obj("tapeRoll", 85.0, 50.0, 100.0, 100.0, 30.0, 0.70, 0.15, [200, 200, 190], cyl(50.0), 0.1),
    obj("markerPen", 25.0, 18.0, 18.0, 130.0, 45.0, 0.50, 0.20, [20, 80, 200], cyl(9.0), 0.0),
    obj("rubiksCube", 90.0, 56.0, 56.0, 56.0, 10.0, 0.55, 0.15, [230, 120, 30], FLAT, 0.0),
    obj("phoneCase", 40.0, 15.0, 75.0, 150.0, 50.0, 0.80, 0.20, [150, 40, 160], FLAT, 0.1),
    obj("calculator", 150.0, 20.0, 80.0, 160.0, 60.0, 0.60, 0.15, [90, 90, 90], FLAT, 0.0),
    obj("toyCar", 75.0, 40.0, 50.0, 100.0, 30.0, 0.45, 0.20, [220, 30, 30], cyl(80.0), 0.05),
    obj("baseball", 145.0, 73.0, 73.0, 73.0, 8.0, 0.75, 0.15, [245, 245, 240], sphere(36.5), 0.1),
    obj("juiceBox", 220.0, 40.0, 60.0, 110.0, 35.0, 0.45, 0.20, [250, 150, 40], FLAT, 0.3),
    obj("spongeBlock", 30.0, 45.0, 90.0, 120.0, 35.0, 1.00, 0.15, [250, 230, 60], FLAT, 0.9),
    obj("metalCan", 200.0, 66.0, 66.0, 120.0, 35.0, 0.35, 0.25, [180, 180, 190], cyl(33.0), 0.0),
    obj("paintBrush", 35.0, 20.0, 30.0, 200.0, 70.0, 0.50, 0.20, [160, 100, 50], cyl(10.0), 0.0),
    obj("deodorant", 130.0, 45.0, 45.0, 140.0, 45.0, 0.40, 0.20, [40, 160, 120], cyl(22.5), 0.0),
    obj("lotionBottle", 190.0, 45.0, 70.0, 170.0, 55.0, 0.35, 0.25, [240, 240, 250], cyl(50.0), 0.2),
    obj("flashlight", 160.0, 35.0, 35.0, 170.0, 50.0, 0.55, 0.15, [20, 20, 20], cyl(17.5), 0.0),
    obj("cardboardBox", 50.0, 60.0, 80.0, 120.0, 40.0, 0.60, 0.15, [170, 130, 90], FLAT, 0.25),
    obj("plushToy", 60.0, 60.0, 70.0, 120.0, 35.0, 1.10, 0.15, [150, 110, 70], FLAT, 0.8),
    obj("stapler", 230.0, 35.0, 40.0, 150.0, 50.0, 0.45, 0.20, [200, 20, 40], FLAT, 0.0),
];

/// A holding pose: the wrist tilts the gripper about its closing axis (x) by
/// `tilt_x` and about its y axis by `tilt_y`, radians. Tilting about x turns
/// gravity within the contact plane and swings the lever arm sideways (torsion
/// on the pads); tilting about y turns gravity into the closing axis (less
/// shear on the pads).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseSpec {
    pub tilt_x: f64,
    pub tilt_y: f64,
}

/// The 16 poses: tilt about x in {0, 30, 60, 90} degrees × tilt about y in
/// {0, 25, 50, 75} degrees.
pub fn pose(index: u8) -> Option<PoseSpec> {
    if index >= 16 {
        return None;
    }
    let deg = std::f64::consts::PI / 180.0;
    let tx = [0.0, 30.0, 60.0, 90.0][(index % 4) as usize];
    let ty = [0.0, 25.0, 50.0, 75.0][(index / 4) as usize];
    Some(PoseSpec { tilt_x: tx * deg, tilt_y: ty * deg })
}

/// Number of holding poses.
pub const NUM_POSES: u8 = 16;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn catalog_spans_poseit_masses_with_unique_names() {
        let min = OBJECTS.iter().map(|o| o.mass_kg).fold(f64::INFINITY, f64::min);
        let max = OBJECTS.iter().map(|o| o.mass_kg).fold(0.0, f64::max);
        assert_eq!((min * 1000.0).round(), 23.0);
        assert_eq!((max * 1000.0).round(), 236.0);
        let mut names: Vec<_> = OBJECTS.iter().map(|o| o.name).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), 26);
        assert!(OBJECTS.iter().all(|o| o.com_offset_m < o.length_m && o.friction > 0.0));
        assert!(OBJECTS.iter().all(|o| (0.0..=1.0).contains(&o.softness)));
        // A curved surface is no wider than the object across the pads.
        for o in &OBJECTS {
            if let Surface::Cylinder(r) | Surface::Sphere(r) = o.surface {
                assert!(r > 0.0 && r <= 0.1, "{}: radius {r}", o.name);
            }
        }
    }

    #[test]
    fn sixteen_distinct_poses() {
        let poses: Vec<_> = (0..NUM_POSES).map(|i| pose(i).unwrap()).collect();
        for (i, a) in poses.iter().enumerate() {
            for b in &poses[i + 1..] {
                assert_ne!(a, b);
            }
        }
        assert!(pose(16).is_none());
    }
}
