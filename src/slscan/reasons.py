"""Reason codes: why a pixel has no measurement.

One table for every stage, stored as uint8 in the ``reason`` arrays. 0 means the
pixel is valid. Codes below 10 are about decoding one camera (1-5 and 8 decode's own, 6
given by rectify, 7 by matching, from decode's maps, to a decoded stripe without a
coordinate), 10-19 from matching, 20-29 from later stages.
"""

VALID = 0
# decode, per camera
SHADOW = 1          # white ~ black: the projector does not light this pixel
LOW_CONTRAST = 2    # some bit's pattern/inverse difference is too small to trust
SATURATED = 3       # a bit undecidable: its pattern and inverse both clipped (the white, without inverses)
OUT_OF_RANGE = 4    # decoded code outside the projector's stripes
INCONSISTENT = 5    # code disagrees with its neighbours (isolated outlier)
OUTSIDE_VIEW = 6    # rectified pixel maps outside the camera image
NO_COORD = 7        # stripe decoded, its boundaries not located (clipped, cut, mixed): no sub-stripe coordinate
INDIRECT = 8        # most coarse bits lose their pattern/inverse contrast: light bounced off the part competes
# match, per left rectified pixel
NO_CODE = 10        # left pixel decoded, but nothing with its code on the right row
OCCLUDED = 11       # left-right check failed: seen by the left camera only
ROW_MISMATCH = 12   # projector row codes disagree between the cameras
DISPARITY_RANGE = 13  # match outside the allowed disparity range
BREAKS_ROW = 14     # disparity off the line of its row neighbours: a mixed pixel at a depth edge
# later stages
POSE_FAILED = 20    # the whole pose failed (e.g. projector off); see the stage log

NAMES = {
    VALID: "valid",
    SHADOW: "shadow",
    LOW_CONTRAST: "low contrast",
    SATURATED: "saturated",
    OUT_OF_RANGE: "code out of range",
    INCONSISTENT: "inconsistent neighbours",
    OUTSIDE_VIEW: "outside camera view",
    NO_COORD: "stripe boundaries not located",
    INDIRECT: "mostly bounced light (interreflection)",
    NO_CODE: "no match on the right row",
    OCCLUDED: "occluded (left-right check)",
    ROW_MISMATCH: "row code mismatch",
    DISPARITY_RANGE: "disparity out of range",
    BREAKS_ROW: "breaks from its row (mixed pixel)",
    POSE_FAILED: "pose failed",
}


def legend():
    """Return the code table as a JSON-friendly dict ``{"0": "valid", ...}`` for attrs."""
    return {str(k): v for k, v in NAMES.items()}
