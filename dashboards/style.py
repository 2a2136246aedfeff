"""Colours shared by the recordings (operator view, identification), so that a series has the
same colour wherever it is drawn."""

PALETTE = [[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189], [140, 86, 75]]
