import numpy as np
import pytest
import torch

from torchface.core.rig import BlendshapeRig, blendshape
from torchface.io.obj import read_obj
from torchface.io.rigs import ICT_FACE_VERTICES, load_rig


def test_rig_reproduces_the_kits_own_objs(ict_rig, ict_mini_path):
    """eq (1) with a one-hot weight gives the kit's expression OBJ, to 1e-5 cm."""
    neutral, _ = read_obj(ict_mini_path / "generic_neutral_mesh.obj")
    n = ICT_FACE_VERTICES
    assert np.abs(ict_rig.neutral.numpy() - neutral[:n]).max() < 1e-5
    for name in ["jawOpen", "mouthSmile_L", "eyeBlink_R"]:
        target, _ = read_obj(ict_mini_path / f"{name}.obj")
        w = torch.zeros(ict_rig.num_shapes)
        w[ict_rig.index(name)] = 1.0
        got = ict_rig(w).double().numpy()
        assert np.abs(got - target[:n]).max() < 1e-5, name


def test_batched_forward_matches_loop(ict_rig):
    g = torch.Generator().manual_seed(0)
    w = torch.rand(2, 3, ict_rig.num_shapes, generator=g)
    out = ict_rig(w)
    assert out.shape == (2, 3, ict_rig.num_vertices, 3)
    one = ict_rig.neutral + torch.einsum("n,nvc->vc", w[1, 2], ict_rig.deltas)
    torch.testing.assert_close(out[1, 2], one, atol=1e-5, rtol=0)


def test_subset_and_dtype(ict_rig):
    lm = ict_rig.landmarks["ibug68"]
    sub = ict_rig.subset(lm)
    assert sub.num_vertices == 68 and sub.names == ict_rig.names
    w = torch.rand(ict_rig.num_shapes, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(sub(w), ict_rig(w)[lm])
    r64 = sub.to(torch.float64)
    assert r64.neutral.dtype == torch.float64 and r64.faces.dtype == torch.long
    assert r64.landmarks == {} or all(v.dtype == torch.long for v in r64.landmarks.values())
    # a mask works the same as indices
    mask = torch.zeros(ict_rig.num_vertices, dtype=torch.bool)
    mask[lm] = True
    assert ict_rig.subset(mask).num_vertices == 68


def test_subset_keeps_faces_inside():
    neutral = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
    faces = torch.tensor([[0, 1, 2], [1, 3, 2]])
    rig = BlendshapeRig(neutral, torch.ones(1, 4, 3), faces, landmarks={"a": [1, 2]})
    sub = rig.subset([1, 2, 3])
    assert sub.faces.tolist() == [[0, 2, 1]]
    assert sub.landmarks["a"].tolist() == [0, 1]


@pytest.mark.parametrize(
    "kwargs, msg",
    [
        (dict(neutral=torch.zeros(4, 2), deltas=torch.zeros(1, 4, 2)), "neutral must be"),
        (dict(neutral=torch.zeros(4, 3), deltas=torch.zeros(1, 5, 3)), "deltas must be"),
        (dict(neutral=torch.zeros(4, 3), deltas=torch.zeros(0, 4, 3)), "no blendshapes"),
        (dict(neutral=torch.full((4, 3), float("nan")), deltas=torch.zeros(1, 4, 3)), "NaN"),
        (
            dict(neutral=torch.zeros(4, 3), deltas=torch.zeros(2, 4, 3), names=["a", "a"]),
            "duplicate",
        ),
        (dict(neutral=torch.zeros(4, 3), deltas=torch.zeros(1, 4, 3), faces=[[0, 1, 9]]), "faces"),
    ],
)
def test_bad_rigs_raise(kwargs, msg):
    with pytest.raises(ValueError, match=msg):
        BlendshapeRig(**kwargs)


def test_blendshape_shape_errors():
    with pytest.raises(ValueError, match="weights must be"):
        blendshape(torch.zeros(4, 3), torch.zeros(2, 4, 3), torch.zeros(3))


def test_ict_head_loads(ict_head_path):
    rig = load_rig(ict_head_path)
    assert rig.num_vertices == 26719 and rig.num_shapes == 53 and rig.units == "cm"


def test_landmarks_cannot_be_assigned_silently(ict_rig):
    import copy

    import pytest

    rig = copy.deepcopy(ict_rig)
    with pytest.raises(TypeError):
        rig.landmarks["mine"] = torch.arange(5)
    rig.add_landmarks("mine", torch.arange(5))
    assert rig.landmarks["mine"].tolist() == [0, 1, 2, 3, 4]
