"""Tests for the safe URDF reader :mod:`torchcmtm.urdf`."""

from __future__ import annotations

import importlib.metadata
import math
import pathlib
import re
import time
import tracemalloc
import warnings

import numpy as np
import pinocchio as pin
import pytest

from torchcmtm import Model
from torchcmtm.urdf import URDFError, URDFJoint, URDFLink, read_urdf

# --------------------------------------------------------------------------- helpers

INERTIA_OK = dict(ixx="1", ixy="0", ixz="0", iyy="1", iyz="0", izz="1")
LIMIT = '<limit effort="1" velocity="1" lower="-1" upper="1"/>'


def link(name: str, mass: str = "1", inertial: bool = True, **inertia: str) -> str:
    """A ``<link>`` with a unit inertia (overridable) or, with ``inertial=False``, none."""
    if not inertial:
        return f'<link name="{name}"/>'
    attrs = " ".join(f'{k}="{v}"' for k, v in {**INERTIA_OK, **inertia}.items())
    return (
        f'<link name="{name}"><inertial><mass value="{mass}"/><inertia {attrs}/></inertial></link>'
    )


def joint(
    name: str, parent: str, child: str, type: str = "revolute", body: str | None = None
) -> str:
    """A ``<joint>``; ``body`` defaults to a z axis and a limit."""
    body = f'<axis xyz="0 0 1"/>{LIMIT}' if body is None else body
    return (
        f'<joint name="{name}" type="{type}"><parent link="{parent}"/><child link="{child}"/>'
        f"{body}</joint>"
    )


def robot(*parts: str) -> str:
    """A ``<robot>`` document from its elements."""
    return '<robot name="r">' + "".join(parts) + "</robot>"


def two_links(joint_xml: str = "", **inertia: str) -> str:
    """Links a (root) and b joined by ``joint_xml`` (a default revolute joint when empty)."""
    return robot(link("a"), link("b", **inertia), joint_xml or joint("j", "a", "b"))


ROBOT_FILES = {
    "panda": "panda_description/urdf/panda.urdf",
    "ur5": "ur_description/urdf/ur5_robot.urdf",
    "solo12": "solo_description/robots/solo12.urdf",
    "talos_reduced": "talos_data/robots/talos_reduced.urdf",
}


def robot_file(robot_name: str) -> pathlib.Path:
    """Locate a URDF of the installed example-robot-data distribution (skip if absent)."""
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError:
        pytest.skip("example-robot-data is not installed")
    relative = ROBOT_FILES[robot_name]
    for file in dist.files or ():
        if str(file).replace("\\", "/").endswith("example-robot-data/robots/" + relative):
            return pathlib.Path(dist.locate_file(file))
    pytest.skip(f"{relative} not found in example-robot-data")


def strip_mimic(text: str) -> str:
    """Remove ``<mimic .../>`` elements (Pinocchio ignores them by default)."""
    return re.sub(r"<mimic\b[^>]*/>", "", text)


# --------------------------------------------------------------------------- real robots


@pytest.mark.filterwarnings("ignore:URDF links without <inertial>")
@pytest.mark.parametrize("robot_name", list(ROBOT_FILES))
def test_real_robot_matches_pinocchio(robot_name: str) -> None:
    pin = pytest.importorskip("pinocchio")
    path = robot_file(robot_name)
    # panda_finger_joint2 mimics finger 1; like Pinocchio's default, read_urdf keeps it as an
    # independent joint (with a warning), which is what stripping the tag gives too.
    if robot_name == "panda":
        with pytest.warns(UserWarning, match="mimic joints are treated as independent"):
            tree = read_urdf(path)
        assert tree == read_urdf(strip_mimic(path.read_text()))
    else:
        tree = read_urdf(path)
    model = pin.buildModelFromUrdf(str(path))
    data = model.createData()
    pin.forwardKinematics(model, data, pin.neutral(model))

    moving = [j for j in tree.joints if j.type != "fixed"]
    assert [j.name for j in moving] == list(model.names[1:])
    assert sum(link.mass for link in tree.links.values()) == pytest.approx(
        sum(inertia.mass for inertia in model.inertias), abs=1e-12
    )

    # Where no fixed joint sits between a moving joint and its moving parent joint (or the
    # root), Pinocchio's joint placement is exactly the joint's <origin>.
    direct_parents = {j.child for j in moving} | {tree.root}
    compared = 0
    for j in moving:
        jid = model.getJointId(j.name)
        assert np.array(data.joints[jid].S).ravel() == pytest.approx(
            (0, 0, 0, *j.axis) if j.type == "revolute" else (*j.axis, 0, 0, 0), abs=1e-12
        )
        idx_q, idx_v = model.joints[jid].idx_q, model.joints[jid].idx_v
        assert (j.lower, j.upper) == (
            model.lowerPositionLimit[idx_q],
            model.upperPositionLimit[idx_q],
        )
        assert (j.velocity, j.effort) == (model.velocityLimit[idx_v], model.effortLimit[idx_v])
        if j.parent in direct_parents:
            placement = model.jointPlacements[jid]
            np.testing.assert_allclose(placement.translation, j.xyz, rtol=0, atol=1e-12)
            np.testing.assert_allclose(
                placement.rotation, pin.rpy.rpyToMatrix(*j.rpy), rtol=0, atol=1e-12
            )
            compared += 1
    assert compared >= 5


def test_real_panda_mimic_joint_rejected_on_request() -> None:
    with pytest.raises(URDFError, match="'panda_finger_joint2'.*mimic joints are not supported"):
        read_urdf(robot_file("panda"), mimic="error")


def test_inertia_check_can_be_downgraded_to_a_warning() -> None:
    xml = two_links(izz="2.001")
    with pytest.raises(URDFError, match="check_inertia=False"):
        read_urdf(xml)
    with pytest.warns(UserWarning, match="physically inconsistent inertias"):
        tree = read_urdf(xml, check_inertia=False)
    assert tree.links["b"].inertia[5] == 2.001


# --------------------------------------------------------------------------- hand-written URDF

HAND_URDF = """
<robot name="hand">
  <link name="base">
    <inertial>
      <origin xyz="0.01 0.02 0.03" rpy="0.1 0.2 0.3"/>
      <mass value="1.5"/>
      <inertia ixx="0.1" ixy="0.01" ixz="0.02" iyy="0.2" iyz="0.03" izz="0.25"/>
    </inertial>
  </link>
  <link name="l1">
    <inertial><mass value="0.5"/>
      <inertia ixx="1e-3" ixy="0" ixz="0" iyy="1e-3" iyz="0" izz="2e-3"/></inertial>
  </link>
  <link name="l2"><inertial><mass value="0.25"/>
    <inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial></link>
  <link name="l3"><inertial><mass value="0"/>
    <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial></link>
  <link name="l4"><inertial><mass value="2"/>
    <inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial></link>
  <!-- file order is the reverse of the (name-sorted) Pinocchio order -->
  <joint name="d_prism" type="prismatic">
    <parent link="base"/><child link="l4"/>
    <origin xyz="1 2 3"/>
    <axis xyz="0 3 4"/>
    <limit lower="-0.5" upper="0.5" velocity="0.7" effort="10"/>
  </joint>
  <joint name="c_fixed" type="fixed">
    <parent link="l2"/><child link="l3"/>
    <origin xyz="0 0 0.125" rpy="3.14159 0 0"/>
  </joint>
  <joint name="b_noaxis" type="revolute">
    <parent link="l1"/><child link="l2"/>
    <limit lower="-1" upper="2" velocity="3" effort="4"/>
  </joint>
  <joint name="a_cont" type="continuous">
    <parent link="base"/><child link="l1"/>
    <origin xyz="0.1 0.2 0.3" rpy="0.1 0 -0.2"/>
    <axis xyz="0 0 2"/>
  </joint>
</robot>
"""


def test_hand_written_urdf_every_field() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # all links have <inertial>: no warning
        tree = read_urdf(HAND_URDF)
    assert (tree.name, tree.root) == ("hand", "base")
    assert tree.joints == (
        URDFJoint(
            "a_cont", "continuous", "base", "l1", (0.1, 0.2, 0.3), (0.1, 0.0, -0.2),
            (0.0, 0.0, 1.0), None, None, None, None,
        ),
        URDFJoint(
            "b_noaxis", "revolute", "l1", "l2", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
            (1.0, 0.0, 0.0), -1.0, 2.0, 3.0, 4.0,
        ),
        URDFJoint(
            "c_fixed", "fixed", "l2", "l3", (0.0, 0.0, 0.125), (3.14159, 0.0, 0.0),
            (1.0, 0.0, 0.0), None, None, None, None,
        ),
        URDFJoint(
            "d_prism", "prismatic", "base", "l4", (1.0, 2.0, 3.0), (0.0, 0.0, 0.0),
            (0.0, 0.6, 0.8), -0.5, 0.5, 0.7, 10.0,
        ),
    )  # fmt: skip
    assert tree.links == {
        "base": URDFLink(
            "base", 1.5, (0.01, 0.02, 0.03), (0.1, 0.2, 0.3),
            (0.1, 0.01, 0.02, 0.2, 0.03, 0.25), True,
        ),
        "l1": URDFLink("l1", 0.5, (0, 0, 0), (0, 0, 0), (1e-3, 0, 0, 1e-3, 0, 2e-3), True),
        "l2": URDFLink("l2", 0.25, (0, 0, 0), (0, 0, 0), (1, 0, 0, 1, 0, 1), True),
        "l3": URDFLink("l3", 0.0, (0, 0, 0), (0, 0, 0), (0,) * 6, True),
        "l4": URDFLink("l4", 2.0, (0, 0, 0), (0, 0, 0), (1, 0, 0, 1, 0, 1), True),
    }  # fmt: skip
    numbers = [
        x
        for j in tree.joints
        for x in (*j.xyz, *j.rpy, *j.axis, j.lower, j.upper, j.velocity, j.effort)
        if x is not None
    ]
    numbers += [x for lk in tree.links.values() for x in (lk.mass, *lk.com_xyz, *lk.inertia)]
    assert all(type(x) is float for x in numbers)


def test_hand_written_order_matches_pinocchio() -> None:
    pin = pytest.importorskip("pinocchio")
    moving = [j.name for j in read_urdf(HAND_URDF).joints if j.type != "fixed"]
    assert moving == list(pin.buildModelFromXML(HAND_URDF).names[1:])


def test_path_and_pathlike_sources(tmp_path: pathlib.Path) -> None:
    file = tmp_path / "hand.urdf"
    file.write_text(HAND_URDF)
    assert read_urdf(file) == read_urdf(str(file)) == read_urdf("\n  " + HAND_URDF)


@pytest.mark.parametrize("source", [None, 123, 1.5, ["r.urdf"]],
                         ids=["none", "int", "float", "list"])
def test_source_type_is_checked(source: object) -> None:
    with pytest.raises(TypeError, match="source must be a URDF file path \\(str, bytes or "
                       f"os.PathLike\\) or a URDF XML document \\(str or bytes\\), got "
                       f"{type(source).__name__}"):
        read_urdf(source)  # type: ignore[arg-type]


def test_bytes_path_source(tmp_path: pathlib.Path) -> None:
    file = tmp_path / "hand.urdf"
    file.write_text(HAND_URDF)
    assert read_urdf(str(file).encode()) == read_urdf(file)


def test_bytes_document_source(tmp_path: pathlib.Path) -> None:
    """The contents of a file opened in binary mode are a document, not a path (they were
    opened as a file name and printed whole in the error)."""
    file = tmp_path / "hand.urdf"
    file.write_text(HAND_URDF)
    data = file.read_bytes()
    assert read_urdf(data) == read_urdf(file)
    assert read_urdf(b"\xef\xbb\xbf \n" + data) == read_urdf(file)
    assert Model.from_urdf(data).link_names == Model.from_urdf(file).link_names


def test_missing_file_names_the_path(tmp_path: pathlib.Path) -> None:
    missing = tmp_path / "nope.urdf"
    with pytest.raises(FileNotFoundError, match=re.escape(str(missing))):
        read_urdf(str(missing))


def test_mimic_on_fixed_joint_is_ignored() -> None:
    body = '<mimic joint="x"/>'
    tree = read_urdf(two_links(joint("j", "a", "b", "fixed", body)))
    assert tree.joints[0].type == "fixed"


def test_massless_links_single_warning() -> None:
    xml = robot(
        link("a", inertial=False),
        link("b"),
        link("c", inertial=False),
        joint("j1", "a", "b"),
        joint("j2", "b", "c"),
    )
    with pytest.warns(UserWarning, match="massless: a, c") as record:
        tree = read_urdf(xml)
    assert len(record) == 1
    assert tree.links["a"] == URDFLink("a", 0.0, (0, 0, 0), (0, 0, 0), (0,) * 6, False)
    assert tree.links["b"].has_inertial


def test_elements_that_are_not_read_are_not_parsed() -> None:
    """Visuals, collisions, materials, transmissions and Gazebo tags are removed before the
    URDF object model reads the document: its rules for them (a <texture> or <mesh> needs
    a filename, a transmission one of two formats) refused files that Pinocchio loads
    (iCub's and Romeo's <texture/>, PR2's wrist transmission)."""
    plain = robot(link("a"), link("b"), joint("j", "a", "b"))
    visual = ('<visual><geometry><mesh/></geometry><material name="m"><texture/>'
              '<color rgba="0 0 0 1"/></material></visual>'
              '<collision><geometry><mesh/></geometry></collision>')
    b = link("b").replace("</link>", visual + "</link>")
    extra = ('<material name="m2"><texture/></material>'
             '<transmission name="t" type="WristTransmission"><rightActuator name="r"/>'
             '<flexJoint name="j" mechanicalReduction="1"/></transmission>'
             '<gazebo reference="b"><material>Gazebo/Grey</material></gazebo>')
    decorated = robot(link("a"), b, joint("j", "a", "b"), extra)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert read_urdf(decorated) == read_urdf(plain)
    pm = pin.buildModelFromXML(decorated)                        # Pinocchio loads it too
    assert pm.nv == 1


def test_parser_notes_on_unread_elements_are_not_printed(capfd) -> None:
    """Tags and attributes the library does not read (a transmission, joint dynamics) give
    no output; the parser's other notes (a scalar element given twice) one warning."""
    body = f'<axis xyz="0 0 1"/>{LIMIT}<dynamics damping="0.1" friction="0" K="3"/>'
    extra = ('<transmission name="t"><type>SimpleTransmission</type><joint name="j">'
             '<hardwareInterface>EffortJointInterface</hardwareInterface><role>x</role>'
             '</joint><actuator name="m"><mechanicalReduction>1</mechanicalReduction>'
             '</actuator></transmission>')
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        tree = read_urdf(robot(link("a"), link("b"), joint("j", "a", "b", body=body), extra))
    assert tree.joints[0].name == "j"
    assert capfd.readouterr().err == ""
    twice = robot(link("a"), '<link name="b"><inertial><mass value="1"/><mass value="2"/>'
                  '<inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial></link>',
                  joint("j", "a", "b"))
    with pytest.warns(UserWarning, match="parser notes: Scalar element defined multiple times"):
        read_urdf(twice)
    assert capfd.readouterr().err == ""


# --------------------------------------------------------------------------- validation errors

def placed(xyz: str) -> str:
    """Two links joined by the default revolute joint with its origin at ``xyz`` (the text)."""
    return two_links(joint("j", "a", "b", body=f'<origin xyz="{xyz}"/><axis xyz="0 0 1"/>{LIMIT}'))


def limited(**limit: str) -> str:
    """Two links joined by a z-axis revolute joint whose ``<limit>`` attributes (effort,
    velocity 1, lower -1, upper 1) are overridden by ``limit``."""
    attrs = " ".join(f'{k}="{v}"' for k, v in
                     {"effort": "1", "velocity": "1", "lower": "-1", "upper": "1", **limit}.items())
    return two_links(joint("j", "a", "b", body=f'<axis xyz="0 0 1"/><limit {attrs}/>'))


INVALID = {
    "malformed": ("<robot name='r'><link name='a'></robot>", "malformed"),
    "not_robot": ("<model><link name='a'/></model>", "must be <robot>, found <model>"),
    "no_links": ("<robot name='r'/>", "no links"),
    "no_root": (
        robot(link("a"), link("b"), joint("j1", "a", "b"), joint("j2", "b", "a")),
        "no root link",
    ),
    "several_roots": (
        robot(link("a"), link("b"), link("c"), joint("j", "a", "b")),
        "several root links: a, c",
    ),
    "cycle": (
        robot(link("r"), link("a"), link("b"), joint("j1", "a", "b"), joint("j2", "b", "a")),
        "kinematic cycle through joints: j1, j2",
    ),
    "two_parents": (
        robot(
            link("a"),
            link("b"),
            link("c"),
            joint("j1", "a", "b"),
            joint("j2", "a", "c"),
            joint("j3", "b", "c"),
        ),
        "link 'c' is the child of two joints: 'j2' and 'j3'",
    ),
    "missing_parent": (two_links(joint("j", "x", "b")), "joint 'j': parent link 'x' does not"),
    "missing_child": (two_links(joint("j", "a", "y")), "joint 'j': child link 'y' does not"),
    "parent_without_link": (
        two_links('<joint name="j" type="fixed"><parent/><child link="b"/></joint>'),
        "joint 'j': <parent> has no 'link' attribute",
    ),
    "no_child_element": (
        two_links('<joint name="j" type="fixed"><parent link="a"/></joint>'),
        "(?s)invalid URDF.*not set in XML: child",
    ),
    "duplicate_link": (robot(link("a"), link("a")), "duplicate link names: a"),
    "duplicate_joint": (
        robot(link("a"), link("b"), link("c"), joint("j", "a", "b"), joint("j", "a", "c")),
        "duplicate joint names: j",
    ),
    "planar": (two_links(joint("j", "a", "b", "planar")), "unsupported joint type 'planar'"),
    "unknown": (two_links(joint("j", "a", "b", "unknown")), "unsupported joint type 'unknown'"),
    "not_a_type": (two_links(joint("j", "a", "b", "banana")), "Invalid joint type: banana"),
    "floating": (two_links(joint("j", "a", "b", "floating")), "floating_base=True"),
    "zero_axis": (
        two_links(joint("j", "a", "b", "continuous", '<axis xyz="0 0 0"/>')),
        "joint 'j': axis must be non-zero",
    ),
    "nan_axis": (
        two_links(joint("j", "a", "b", "continuous", '<axis xyz="nan 0 1"/>')),
        "joint 'j' <axis>: expected finite",
    ),
    "inf_origin": (
        two_links(joint("j", "a", "b", "fixed", '<origin xyz="inf 0 0"/>')),
        r"joint 'j' <origin xyz>: expected finite",
    ),
    "nan_rpy": (
        two_links(joint("j", "a", "b", "fixed", '<origin rpy="0 nan 0"/>')),
        r"joint 'j' <origin rpy>: expected finite",
    ),
    "inf_limit": (
        two_links(joint("j", "a", "b", body='<limit effort="1" velocity="1" lower="-inf"/>')),
        "joint 'j' <limit>: expected finite",
    ),
    "nan_com": (
        robot(
            '<link name="a"><inertial><origin xyz="0 nan 0"/><mass value="1"/>'
            '<inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial></link>'
        ),
        r"link 'a' <inertial> <origin xyz>: expected finite",
    ),
    "inf_mass": (two_links().replace('value="1"', 'value="1e999"'), "<mass value>: expected"),
    "nan_inertia": (two_links(ixy="nan"), "link 'b' <inertia>: expected finite"),
    "negative_mass": (robot(link("a", mass="-0.1")), "link 'a': mass must be >= 0"),
    "not_psd": (two_links(ixy="2"), "link 'b': inertia matrix must be positive semi-definite"),
    # within the triangle rule's slack (1e-6 relative), outside the PSD tolerance (1e-12)
    "slightly_negative_moment": (two_links(ixx="-1e-10"),
                                 "link 'b': inertia matrix must be positive semi-definite"),
    "triangle": (two_links(izz="2.001"), "link 'b': principal moments .* triangle inequality"),
    "no_inertia_element": (
        robot('<link name="a"><inertial><mass value="1"/></inertial></link>'),
        "link 'a': <inertial> has no <inertia>",
    ),
    "mimic": (
        two_links(joint("j", "a", "b", body=f'<axis xyz="0 0 1"/>{LIMIT}<mimic joint="k"/>')),
        "joint 'j': mimic joints are not supported",
    ),
    "lower_above_upper": (
        two_links(
            joint("j", "a", "b", body='<limit effort="1" velocity="1" lower="2" upper="1"/>')
        ),
        "joint 'j': limit lower=2.0 is greater than upper=1.0",
    ),
    "prismatic_lower_above_upper": (
        two_links(joint("j", "a", "b", "prismatic",
                        body='<limit effort="1" velocity="1" lower="2" upper="1"/>')),
        "joint 'j': limit lower=2.0 is greater than upper=1.0",
    ),
    # Python's float() reads these; URDF parsers in C++ (urdfdom) refuse them
    "underscore_number": (placed("1_0 0 0"),
                          r"joint 'j': <origin xyz> must be decimal numbers, found '1_0 0 0'"),
    "hex_inertia": (two_links(ixy="0x1"), r"link 'b': <inertia ixy> must be decimal numbers"),
    "arabic_digits": (robot(link("a", mass="\u0662\u0665")),
                      r"link 'a': <mass value> must be decimal numbers"),
    "fullwidth_digit": (placed("\uff11 0 0"), r"joint 'j': <origin xyz> must be decimal numbers"),
    "no_break_space": (placed("1\u00a00 0"), r"joint 'j': <origin xyz> must be decimal numbers"),
    "limit_text": (limited(upper="1 rad"),
                   r"joint 'j': <limit upper> must be decimal numbers, found '1 rad'"),
    "axis_without_xyz": (
        two_links(joint("j", "a", "b", body=f"<axis/>{LIMIT}")),
        "joint 'j': <axis> has no 'xyz' attribute",
    ),
    "revolute_without_limit": (
        two_links(joint("j", "a", "b", body='<axis xyz="0 0 1"/>')),
        "joint 'j': a revolute joint needs a <limit> element .* 'continuous'",
    ),
    "prismatic_without_limit": (
        two_links(joint("j", "a", "b", "prismatic", body='<axis xyz="0 0 1"/>')),
        r"joint 'j': a prismatic joint needs a <limit> element \(URDF specification\)$",
    ),
    "negative_velocity_limit": (limited(velocity="-2"),
                                r"joint 'j': limit velocity=-2.0 must be >= 0"),
    "negative_effort_limit": (limited(effort="-1"), r"joint 'j': limit effort=-1.0 must be >= 0"),
}


@pytest.mark.parametrize("case", list(INVALID))
def test_invalid_urdf_raises(case: str) -> None:
    xml, phrase = INVALID[case]
    with pytest.raises(URDFError, match=phrase):
        read_urdf(xml, mimic="error")


def test_xml_string_with_byte_order_mark() -> None:
    tree = read_urdf("\ufeff" + two_links())
    assert [j.name for j in tree.joints] == ["j"]


def test_triangle_tolerance_accepts_degenerate_rod() -> None:
    # A thin rod (moments 0, 1, 1) sits exactly on the triangle inequality.
    tree = read_urdf(two_links(ixx="0", iyy="1", izz="1"))
    assert tree.links["b"].inertia == (0.0, 0.0, 0.0, 1.0, 0.0, 1.0)


# --------------------------------------------------------------------------- hostile XML


def billion_laughs(in_attribute: bool) -> str:
    """10 nested entities, each referencing the previous one 10 times (10**10 'lol's)."""
    decls = ['<!ENTITY lol0 "lol">'] + [
        f'<!ENTITY lol{i} "{f"&lol{i - 1};" * 10}">' for i in range(1, 10)
    ]
    body = '<robot name="&lol9;"/>' if in_attribute else '<robot name="r">&lol9;</robot>'
    return '<?xml version="1.0"?>\n<!DOCTYPE robot [\n' + "\n".join(decls) + "\n]>\n" + body


@pytest.mark.parametrize("in_attribute", [False, True])
def test_billion_laughs_rejected_fast_and_small(in_attribute: bool) -> None:
    xml = billion_laughs(in_attribute)
    tracemalloc.start()
    start = time.perf_counter()
    try:
        with pytest.raises(URDFError, match="(?i)entit"):
            read_urdf(xml)
        elapsed = time.perf_counter() - start
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert elapsed < 1.0
    assert peak < 10 * 2**20


@pytest.mark.parametrize(
    "body", ['<robot name="r">&x;<link name="a"/></robot>', '<robot name="&x;"/>']
)
def test_external_entity_rejected_without_reading(tmp_path: pathlib.Path, body: str) -> None:
    secret = tmp_path / "secret.txt"
    secret.write_text("S3CR3T-7f2c")
    xml = f'<?xml version="1.0"?><!DOCTYPE robot [<!ENTITY x SYSTEM "{secret.as_uri()}">]>{body}'
    start = time.perf_counter()
    with pytest.raises(URDFError, match="(?i)entit") as info:
        read_urdf(xml)
    assert time.perf_counter() - start < 1.0
    assert "S3CR3T" not in str(info.value) and "S3CR3T" not in repr(info.value.args)


def test_entity_reference_with_external_dtd_rejected() -> None:
    xml = '<!DOCTYPE robot SYSTEM "http://example.com/robot.dtd"><robot name="r">&x;</robot>'
    with pytest.raises(URDFError, match="entity references"):
        read_urdf(xml)


def test_unused_entity_declaration_rejected() -> None:
    xml = '<!DOCTYPE robot [<!ENTITY x "y">]>' + robot(link("a"))
    with pytest.raises(URDFError, match="DOCTYPE declares XML entities"):
        read_urdf(xml)


def test_doctype_without_entities_and_predefined_entities_accepted() -> None:
    xml = '<!DOCTYPE robot [<!ELEMENT robot ANY>]><robot name="a&amp;b">' + link("a") + "</robot>"
    tree = read_urdf(xml)
    assert tree.name == "a&b" and math.isclose(tree.links["a"].mass, 1.0)
