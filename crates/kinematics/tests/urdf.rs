//! Loading the bundled humanoid and rejecting malformed URDF with errors that name the culprit.

mod common;

use mneme_kinematics::{JointKind, KinematicsError, LoadOptions, Model};

#[test]
fn bundled_humanoid_structure() {
    let bytes = std::fs::read(common::fixtures().join("humanoid.urdf")).unwrap();
    assert_eq!(bytes.last(), Some(&0u8), "the bundled file really ends in a NUL byte");
    let m = common::humanoid();
    assert_eq!(m.links.len(), 16);
    assert_eq!(m.joints.len(), 15);
    assert_eq!(m.links[0].name, "base");
    let spherical = m.joints.iter().filter(|j| j.kind == JointKind::Spherical).count();
    let revolute = m.joints.iter().filter(|j| matches!(j.kind, JointKind::Revolute { .. })).count();
    assert_eq!((spherical, revolute), (8, 4));
    assert_eq!(m.num_values, 8 * 4 + 4);
    assert_eq!(m.num_dofs, 8 * 3 + 4);
    assert!((m.total_mass() - 45.0001).abs() < 1e-9, "mass {}", m.total_mass());
    // Scale 0.25 applied: chest joint is 0.944604 * 0.25 above the root.
    let chest = &m.joints[m.joint_index("chest").unwrap()];
    assert!((chest.origin.translation.vector.y - 0.944604 * 0.25).abs() < 1e-12);
    let knee = &m.joints[m.joint_index("right_knee").unwrap()];
    // The URDF writes the limit as -3.14, not π.
    #[allow(clippy::approx_constant)]
    let lower = -3.14;
    assert_eq!(knee.kind.limits(), Some((lower, 0.0)));
    // Joints are topologically ordered: a joint's parent link was reached earlier.
    for (i, j) in m.joints.iter().enumerate() {
        assert!(j.parent_link == 0 || m.links[j.parent_link].parent_joint.unwrap() < i);
    }
}

fn load(text: &str) -> Result<Model, KinematicsError> {
    Model::from_urdf_str(text, LoadOptions::default())
}

const LINKS: &str = r#"<link name="a"/><link name="b"/>"#;

#[test]
fn rejects_unknown_link_naming_the_joint() {
    let e = load(&format!(
        r#"<robot name="r">{LINKS}<joint name="j1" type="revolute"><parent link="a"/><child link="zz"/><axis xyz="0 0 1"/><limit lower="0" upper="1" effort="1" velocity="1"/></joint></robot>"#
    ))
    .unwrap_err();
    let msg = e.to_string();
    assert!(msg.contains("j1") && msg.contains("zz"), "{msg}");
}

#[test]
fn rejects_zero_axis_and_planar() {
    let zero = load(&format!(
        r#"<robot name="r">{LINKS}<joint name="hinge" type="continuous"><parent link="a"/><child link="b"/><axis xyz="0 0 0"/></joint></robot>"#
    ))
    .unwrap_err();
    assert!(matches!(&zero, KinematicsError::UnsupportedJoint { joint, .. } if joint == "hinge"), "{zero}");
    let planar = load(&format!(
        r#"<robot name="r">{LINKS}<joint name="slide" type="planar"><parent link="a"/><child link="b"/></joint></robot>"#
    ))
    .unwrap_err();
    assert!(planar.to_string().contains("slide"), "{planar}");
}

#[test]
fn rejects_inverted_limits() {
    let e = load(&format!(
        r#"<robot name="r">{LINKS}<joint name="knee" type="revolute"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/><limit lower="1" upper="-1" effort="1" velocity="1"/></joint></robot>"#
    ))
    .unwrap_err();
    assert!(e.to_string().contains("knee"), "{e}");
}

#[test]
fn rejects_two_roots_and_double_parents() {
    let e = load(r#"<robot name="r"><link name="a"/><link name="b"/></robot>"#).unwrap_err();
    assert!(matches!(e, KinematicsError::BadTree(_)), "{e}");
    let e = load(
        r#"<robot name="r"><link name="a"/><link name="b"/><link name="c"/>
        <joint name="j1" type="fixed"><parent link="a"/><child link="c"/></joint>
        <joint name="j2" type="fixed"><parent link="b"/><child link="c"/></joint></robot>"#,
    )
    .unwrap_err();
    assert!(e.to_string().contains("j1") && e.to_string().contains("j2"), "{e}");
}

#[test]
fn malformed_xml_is_an_error_not_a_panic() {
    for text in [
        "",
        "<robot",
        "<robot name='r'><link name='a'></robot>",
        "\0\0\0",
        "<robot name='r'><link name='a'/><joint name='j' type='weird'><parent link='a'/><child link='a'/></joint></robot>",
    ] {
        assert!(load(text).is_err(), "{text:?} should fail");
    }
    let truncated = std::fs::read_to_string(common::fixtures().join("humanoid.urdf")).unwrap();
    assert!(load(&truncated[..truncated.len() / 2]).is_err());
}

#[test]
fn bad_scale_is_rejected() {
    let e = Model::from_urdf_str(
        "<robot name='r'><link name='a'/></robot>",
        LoadOptions { scale: -1.0, ..Default::default() },
    );
    assert!(e.is_err());
}

#[test]
fn embedded_humanoid_equals_the_fixture() {
    let embedded = mneme_kinematics::bundled_humanoid().unwrap();
    let file = common::humanoid();
    assert_eq!(embedded.links.len(), file.links.len());
    assert_eq!(format!("{:?}", embedded.joints), format!("{:?}", file.joints));
}
