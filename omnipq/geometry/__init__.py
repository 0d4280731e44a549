"""Pure geometry on numpy arrays and torch tensors: quads, boxes, transforms."""
