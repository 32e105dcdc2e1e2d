import pytest

from hbm import networks
from hbm.networks import Network, Variable


def test_eq1_is_the_paper_network():
    net = networks.eq1(objects=("mug", "rubik_cube"), tasks=("pickup_place", "pickup_pour"))
    spec = {
        "B": (("strong_sudden", "light_sudden", "strong_sustained", "light_sustained"), "trial", ()),
        "S": (("failure", "success"), "trial", ("B",)),
        "O": (("mug", "rubik_cube"), "trial", ("B",)),
        "T": (("pickup_place", "pickup_pour"), "trial", ("B", "O")),
        "P": (("light", "strong"), "sample", ("B", "S", "O", "T")),
        "F1": (("low", "medium", "high"), "sample", ("P",)),
        "F2": (("low", "medium", "high"), "sample", ("P",)),
        "F3": (("low", "medium", "high"), "sample", ("P",)),
        "X": (("low", "medium", "high"), "sample", ("O", "T")),
        "V": (("slow", "fast"), "sample", ("S", "O", "T")),
    }
    assert set(net.names) == set(spec)
    for name, (states, plate, parents) in spec.items():
        assert net[name].states == states
        assert net[name].plate == plate
        assert net[name].parents == parents
    assert net.table_shape("P") == (4, 2, 2, 2, 2)
    assert net.table_shape("B") == (4,)
    assert net.roots() == ("B",)
    order = net.order
    for v in net:
        assert all(order.index(p) < order.index(v.name) for p in v.parents)


def test_custom_objects_and_tasks():
    net = networks.eq1(objects=("mug", "cube", "bottle"), tasks=("place",) * 1 + ("pour",))
    assert net["O"].states == ("mug", "cube", "bottle")
    assert net.table_shape("T") == (4, 3, 2)


def test_variants():
    fv = networks.force_velocity()
    assert fv["V"].parents == ("S", "O", "T", "P")
    five = networks.five_fingers()
    forces = [n for n in five.names if "F" in n and five[n].parents == ("P",)]
    assert len(forces) == 14  # thumb 2 + four fingers x 3 Tekscan regions
    flex = [n for n in five.names if n.endswith("X")]
    assert len(flex) == 5
    assert {"F1", "F2", "F3", "X"} <= set(five.names)  # the index finger keeps the paper's names
    assert five["thumb_F2"].parents == ("P",) and "thumb_F3" not in five
    fp = networks.grasp_network(flexure_on_power=True)
    assert fp["X"].parents == ("O", "T", "P")
    with pytest.raises(ValueError, match="unknown fingers"):
        networks.grasp_network(fingers=("pinky",))


def _v(name, parents=(), plate="trial", states=("a", "b")):
    return Variable(name, states, plate, parents)


@pytest.mark.parametrize("variables, match", [
    ((_v("A"), _v("A")), "'A': duplicate name"),
    ((_v("A", ("Z",)),), "'A': unknown parent 'Z'"),
    ((_v("A", ("B",)), _v("B", ("A",))), "cycle"),
    ((_v("A", ("A",)),), "'A': is its own parent"),
    ((_v("A", states=("only",)),), "'A': needs at least 2 states"),
    ((_v("A", plate="bag"),), "'A': plate must be"),
    ((_v("Y", plate="sample"), _v("A", ("Y",))), "'A': trial-level variable cannot have the sample-level parent 'Y'"),
    ((_v("A", states=("x", "x")),), "'A': duplicate state labels"),
    ((_v("not valid"),), "must be a Python identifier"),
])
def test_validation_names_the_variable(variables, match):
    with pytest.raises(ValueError, match=match):
        Network(variables)


def test_d_separation_textbook_cases():
    # A -> C <- B, C -> D
    net = Network((_v("A"), _v("B"), _v("C", ("A", "B")), _v("D", ("C",))))
    assert net.d_separated("A", "B")
    assert not net.d_separated("A", "B", ["C"])  # explaining away
    assert not net.d_separated("A", "B", ["D"])  # descendant of the collider
    assert not net.d_separated("A", "D")
    assert net.d_separated("A", "D", ["C"])


def test_spec_round_trip_and_hashable():
    net = networks.eq1()
    again = networks.from_spec(networks.to_spec(net), name=net.name)
    assert again == net and hash(again) == hash(net)
    with pytest.raises(ValueError, match="'B': spec lacks"):
        networks.from_spec({"B": {"states": ["a", "b"]}})


def test_code_and_describe():
    net = networks.eq1()
    assert net.code("B", "light_sudden") == 1
    with pytest.raises(ValueError, match="unknown state 'heavy'"):
        net.code("P", "heavy")
    assert "P(P | B, S, O, T)" in net.describe()
    with pytest.raises(KeyError, match="unknown variable 'Q'"):
        net["Q"]
