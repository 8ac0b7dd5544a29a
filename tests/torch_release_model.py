"""Plain-PyTorch reference of the CoDEPS release network (no torchvision), used only by tests.

Module attributes are named so that each module's state_dict() yields exactly the keys of the
official checkpoint (`cityscapes_pretrain.pth`). Forward passes compute what the release computes, NCHW.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

STAGES = {18: ((2, 2, 2, 2), False), 34: ((3, 4, 6, 3), False), 50: ((3, 4, 6, 3), True),
          101: ((3, 4, 23, 3), True)}
MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, inplanes, planes, stride=1, downsample=None):
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = downsample

    def forward(self, x):
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, inplanes, planes, stride=1, downsample=None):
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * 4, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * 4)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x):
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


class TorchResNet(nn.Module):
    """torchvision.models.ResNet's layout (conv1, bn1, relu, maxpool, layer1..4, avgpool, fc)."""

    def __init__(self, depth, in_channels=3):
        super().__init__()
        blocks, bottleneck = STAGES[depth]
        block = Bottleneck if bottleneck else BasicBlock
        self.inplanes = 64
        self.conv1 = nn.Conv2d(in_channels, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = self._make_layer(block, 64, blocks[0])
        self.layer2 = self._make_layer(block, 128, blocks[1], 2)
        self.layer3 = self._make_layer(block, 256, blocks[2], 2)
        self.layer4 = self._make_layer(block, 512, blocks[3], 2)
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Linear(512 * block.expansion, 1000)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def _make_layer(self, block, planes, num_blocks, stride=1):
        downsample = None
        if stride != 1 or self.inplanes != planes * block.expansion:
            downsample = nn.Sequential(
                nn.Conv2d(self.inplanes, planes * block.expansion, 1, stride, bias=False),
                nn.BatchNorm2d(planes * block.expansion))
        layers = [block(self.inplanes, planes, stride, downsample)]
        self.inplanes = planes * block.expansion
        layers += [block(self.inplanes, planes) for _ in range(1, num_blocks)]
        return nn.Sequential(*layers)


class ResnetEncoder(nn.Module):
    """The release's backbone wrapper: attribute `encoder`, returns the 5 stage features."""

    def __init__(self, depth, in_channels=3):
        super().__init__()
        self.encoder = TorchResNet(depth, in_channels)

    def forward(self, x):
        e = self.encoder
        feats = [e.relu(e.bn1(e.conv1(x)))]
        feats.append(e.layer1(e.maxpool(feats[-1])))
        feats.append(e.layer2(feats[-1]))
        feats.append(e.layer3(feats[-1]))
        feats.append(e.layer4(feats[-1]))
        return feats


def _decoder_convs(num_ch_enc):
    dec = (16, 32, 64, 128, 256)
    upconvs_0, upconvs_1 = nn.ModuleDict(), nn.ModuleDict()
    for i in range(4, -1, -1):
        cin = num_ch_enc[-1] if i == 4 else dec[i + 1]
        upconvs_0[str(i)] = nn.Sequential(nn.Conv2d(cin, dec[i], 3, 1, 1), nn.ELU(inplace=True))
        cin = dec[i] + (num_ch_enc[i - 1] if i > 0 else 0)
        upconvs_1[str(i)] = nn.Sequential(nn.Conv2d(cin, dec[i], 3, 1, 1), nn.ELU(inplace=True))
    return upconvs_0, upconvs_1


def _decode(upconvs_0, upconvs_1, feats):
    x, outs = feats[-1], {}
    for i in range(4, -1, -1):
        x = [F.interpolate(upconvs_0[str(i)](x), scale_factor=2, mode="nearest")]
        if i > 0:
            x.append(feats[i - 1])
        x = upconvs_1[str(i)](torch.cat(x, 1))
        outs[i] = x
    return outs


class DepthHead(nn.Module):
    def __init__(self, num_ch_enc):
        super().__init__()
        self.upconvs_0, self.upconvs_1 = _decoder_convs(num_ch_enc)
        self.dispconvs = nn.ModuleDict({
            str(s): nn.Sequential(nn.ReflectionPad2d(1), nn.Conv2d((16, 32, 64, 128)[s], 1, 3))
            for s in range(4)})

    def forward(self, feats):
        """Returns (depth, disp) at scale 0, [B, 1, H, W]."""
        outs = _decode(self.upconvs_0, self.upconvs_1, feats)
        disp = torch.sigmoid(self.dispconvs["0"](outs[0]))
        depth = 1 / (1 / 100 + (1 / 0.1 - 1 / 100) * disp)
        return depth, disp


class SemanticHead(nn.Module):
    def __init__(self, num_ch_enc, num_classes):
        super().__init__()
        self.upconvs_0, self.upconvs_1 = _decoder_convs(num_ch_enc)
        self.semconv_guda = nn.Conv2d(240, num_classes, 3, padding=1)

    def forward(self, feats, return_logits=False):
        """Softmax probabilities as the release (or the logits before it), [B, C, H, W]."""
        outs = _decode(self.upconvs_0, self.upconvs_1, feats)
        mem = [outs[i] for i in (3, 2, 1, 0)]
        size = mem[-1].shape[-2:]
        mem = [F.interpolate(m, size, mode="bilinear", align_corners=False) for m in mem]
        logits = self.semconv_guda(torch.cat(mem, 1))
        return logits if return_logits else torch.softmax(logits, 1)


def _separable(cin, cout):
    return nn.Sequential(
        nn.Conv2d(cin, cin, 5, 1, 2, groups=cin, bias=False), nn.BatchNorm2d(cin),
        nn.ReLU(inplace=True),
        nn.Conv2d(cin, cout, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class _InstanceDecoder(nn.Module):
    def __init__(self, num_ch_enc):
        super().__init__()
        self.net = nn.ModuleDict()
        project, dec = (64, 32, 16), (256, 128, 128)
        for i in range(3):
            self.net[f"project_{i}"] = nn.Sequential(
                nn.Conv2d(num_ch_enc[-(i + 2)], project[i], 1, bias=False),
                nn.BatchNorm2d(project[i]), nn.ReLU(inplace=True))
            cin = (dec[0] if i == 0 else dec[i - 1]) + project[i]
            self.net[f"fuse_{i}"] = _separable(cin, dec[i])
        self.net["conv"] = nn.Sequential(nn.Conv2d(num_ch_enc[-1], dec[0], 1, bias=False))

    def forward(self, feats):
        x = self.net["conv"](feats[-1])
        for i in range(3):
            skip = self.net[f"project_{i}"](feats[-(i + 2)])
            x = F.interpolate(x, size=skip.shape[2:], mode="bilinear", align_corners=True)
            x = self.net[f"fuse_{i}"](torch.cat([x, skip], 1))
        return x


class _InstanceOutput(nn.Module):
    def __init__(self, out_channels):
        super().__init__()
        self.net = nn.ModuleDict()
        self.net["depth_conv"] = _separable(128, 32)
        self.net["conv"] = nn.Conv2d(32, out_channels, 1)

    def forward(self, x):
        x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)
        x = self.net["depth_conv"](x)
        x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)
        return self.net["conv"](x)


class InstanceHead(nn.Module):
    def __init__(self, num_ch_enc, use_thing_mask=False):
        super().__init__()
        self.decoder = _InstanceDecoder(num_ch_enc)
        self.center_head = _InstanceOutput(1)
        self.offset_head = _InstanceOutput(2)
        self.thing_mask_head = (nn.Sequential(_InstanceOutput(2), nn.Softmax(dim=1))
                                if use_thing_mask else None)

    def forward(self, feats):
        x = self.decoder(feats)
        thing = self.thing_mask_head(x) if self.thing_mask_head is not None else None
        return self.center_head(x), self.offset_head(x), thing


def rot_from_axisangle(vec):
    angle = torch.norm(vec, 2, 2, True)
    axis = vec / (angle + 1e-7)
    ca, sa = torch.cos(angle), torch.sin(angle)
    c = 1 - ca
    x, y, z = (axis[..., k].unsqueeze(1) for k in range(3))
    rot = torch.zeros((vec.shape[0], 4, 4))
    rot[:, 0, 0] = torch.squeeze(x * x * c + ca)
    rot[:, 0, 1] = torch.squeeze(x * y * c - z * sa)
    rot[:, 0, 2] = torch.squeeze(z * x * c + y * sa)
    rot[:, 1, 0] = torch.squeeze(x * y * c + z * sa)
    rot[:, 1, 1] = torch.squeeze(y * y * c + ca)
    rot[:, 1, 2] = torch.squeeze(y * z * c - x * sa)
    rot[:, 2, 0] = torch.squeeze(z * x * c - y * sa)
    rot[:, 2, 1] = torch.squeeze(y * z * c + x * sa)
    rot[:, 2, 2] = torch.squeeze(z * z * c + ca)
    rot[:, 3, 3] = 1
    return rot


def transformation_from_parameters(axisangle, translation, invert=False):
    rot = rot_from_axisangle(axisangle)
    t = translation.clone()
    if invert:
        rot = rot.transpose(1, 2)
        t = t * -1
    trans = torch.eye(4).repeat(t.shape[0], 1, 1)
    trans[:, :3, 3] = t.reshape(-1, 3)
    return torch.matmul(rot, trans) if invert else torch.matmul(trans, rot)


class PoseHead(nn.Module):
    def __init__(self, num_ch_enc):
        super().__init__()
        self.net = nn.ModuleList([nn.Conv2d(num_ch_enc[-1], 256, 1), nn.Conv2d(256, 256, 3, 1, 1),
                                  nn.Conv2d(256, 256, 3, 1, 1), nn.Conv2d(256, 12, 1)])

    def forward(self, feats, invert_pose=False):
        out = F.relu(self.net[0](feats[-1]))
        for i in range(1, 4):
            out = self.net[i](out)
            if i != 3:
                out = F.relu(out)
        out = 0.01 * out.mean(3).mean(2).view(-1, 2, 1, 6)
        return transformation_from_parameters(out[..., :3][:, 0], out[..., 3:][:, 0], invert_pose)


def channels(depth):
    return (64, 256, 512, 1024, 2048) if STAGES[depth][1] else (64, 64, 128, 256, 512)


class ReleaseModel(nn.Module):
    """All release modules under their checkpoint names (flow_head is None, as in the release)."""

    def __init__(self, encoder_depth=18, pose_depth=18, num_classes=14, thing_mask=False):
        super().__init__()
        enc_ch = channels(encoder_depth)
        self.backbone_po_depth = ResnetEncoder(encoder_depth)
        self.backbone_pose_sflow = ResnetEncoder(pose_depth, in_channels=6)
        self.depth_head = DepthHead(enc_ch)
        self.pose_head = PoseHead(channels(pose_depth))
        self.semantic_head = SemanticHead(enc_ch, num_classes)
        self.instance_head = InstanceHead(enc_ch, thing_mask)

    def release_state_dict(self):
        """{module name: module.state_dict()} as in the checkpoint's "state_dict" entry."""
        out = {name: getattr(self, name).state_dict() for name in
               ("backbone_po_depth", "backbone_pose_sflow", "depth_head", "pose_head",
                "semantic_head", "instance_head")}
        out["flow_head"] = None
        return out

    @staticmethod
    def normalize(x):
        mean = torch.tensor(MEAN).view(1, 3, 1, 1)
        std = torch.tensor(STD).view(1, 3, 1, 1)
        return (x - mean) / std

    def forward(self, prev, cur, nxt):
        """Images [B, 3, H, W] in [0, 1]. Returns a dict of the release's outputs (NCHW)."""
        prev, cur, nxt = (self.normalize(x) for x in (prev, cur, nxt))
        feats = self.backbone_po_depth(cur)
        depth, disp = self.depth_head(feats)
        # InstanceHead.forward, unrolled to also return the thing-mask logits before its softmax.
        inst = self.instance_head
        decoded = inst.decoder(feats)
        center, offset = inst.center_head(decoded), inst.offset_head(decoded)
        thing_logits = None if inst.thing_mask_head is None else inst.thing_mask_head[0](decoded)
        pose_feats_prev = self.backbone_pose_sflow(torch.cat([prev, cur], 1))
        pose_feats_next = self.backbone_pose_sflow(torch.cat([cur, nxt], 1))
        return {
            "features": feats,
            "depth": depth,
            "disp": disp,
            # The release's semantic head returns softmax(logits): compare the logits.
            "semantic_logits": self.semantic_head(feats, return_logits=True),
            "center": center,
            "offset": offset,
            "thing_mask_logits": thing_logits,
            "pose_to_prev": self.pose_head(pose_feats_prev, invert_pose=True),
            "pose_to_next": self.pose_head(pose_feats_next),
        }
