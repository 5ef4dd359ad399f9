"""Session 11: the comparator head of cmp_train.py, loaded from its file (shared by cmp_train.py and exp.py --head)."""
import torch
import torch.nn.functional as F


class Head(torch.nn.Module):
    """g = W (f_cell - b) per cell of the match trunk's features [C * 16], optionally times a weight per cell;
    returns unit vectors (their dot product is the score)."""

    def __init__(self, C, dim, cells):
        super().__init__()
        self.C = C
        self.W = torch.nn.Parameter(torch.eye(dim, C))
        self.b = torch.nn.Parameter(torch.zeros(C))
        self.cell_w = torch.nn.Parameter(torch.ones(16)) if cells else None
        self.log_scale = torch.nn.Parameter(torch.tensor(3.0))

    def forward(self, f):
        x = f.view(*f.shape[:-1], self.C, 16)
        g = torch.einsum("dc,...cs->...ds", self.W, x - self.b[:, None])
        if self.cell_w is not None:
            g = g * self.cell_w
        return F.normalize(g.flatten(-2), dim=-1)


def load_head(path):
    d = torch.load(path, weights_only=False)
    h = Head(d["C"], d["dim"], d["cells"])
    h.load_state_dict(d["state"])
    return h.eval()


class FineTunedTrunk(torch.nn.Module):
    """The match trunk with its last blocks (from ``first_block`` on) replaced by fine-tuned copies: images
    [N, 3, H, W] in [0, 1] -> unit match features, as SpatialMatchEncoder's, pooled to its grid."""

    def __init__(self, match_encoder, first_block, state=None):
        super().__init__()
        import copy
        self.enc = match_encoder
        self.first = first_block
        self.top = copy.deepcopy(torch.nn.Sequential(*list(match_encoder.net._blocks)[first_block:]))
        if state is not None:
            self.top.load_state_dict(state)

    def bottom(self, grey112):
        """Frozen part: grey [N, 1, 112, 112] in [0, 1] -> block maps."""
        from pfs_cli.model.efficientnet import signed_norm
        net = self.enc.net
        x = signed_norm(grey112).expand(-1, 3, -1, -1)
        x = F.relu6(net._bn0(net._conv_stem(x)))
        return torch.nn.Sequential(*list(net._blocks)[:self.first])(x)

    def head(self, maps):
        return F.normalize(F.adaptive_avg_pool2d(self.top(maps), self.enc.grid).flatten(1), dim=1)

    def forward(self, images):
        grey = (images * images.new_tensor([0.299, 0.587, 0.114]).view(3, 1, 1)).sum(-3, keepdim=True)
        x = F.interpolate(grey, size=(self.enc.size_px,) * 2, mode="bilinear", align_corners=False, antialias=True)
        return self.head(self.bottom(x))


def load_comparator(path, model):
    """images [N, 3, H, W] in [0, 1] -> unit features, for a head file of cmp_train.py or cmp_ft.py."""
    d = torch.load(path, weights_only=False)
    if d.get("kind") == "ft":
        m = FineTunedTrunk(model.match_encoder, d["first_block"], d["state"]).eval()
        return lambda images: m(images.float())
    h = load_head(path)
    return lambda images: h(model.match_encoder(images.float()).float())
