"""The 14 classes CoDEPS predicts, which of them are things, and the void label."""

CLASS_NAMES: tuple[str, ...] = (
    "road", "sidewalk", "building", "fence", "pole", "traffic_sign", "vegetation", "terrain", "sky",
    "person", "rider", "car", "truck", "two_wheeler",
)
NUM_CLASSES = len(CLASS_NAMES)
THING_IDS: tuple[int, ...] = (9, 10, 11, 12, 13)
STUFF_IDS: tuple[int, ...] = tuple(i for i in range(NUM_CLASSES) if i not in THING_IDS)
IGNORE_LABEL = 255
LABEL_DIVISOR = 1000
SKY = CLASS_NAMES.index("sky")

# Cityscapes colours of the classes above (the palette of cityscapesscripts' label table).
PALETTE: tuple[tuple[int, int, int], ...] = (
    (128, 64, 128), (244, 35, 232), (70, 70, 70), (190, 153, 153), (153, 153, 153),
    (220, 220, 0), (107, 142, 35), (152, 251, 152), (70, 130, 180),
    (220, 20, 60), (255, 0, 0), (0, 0, 142), (0, 0, 70), (119, 11, 32),
)
