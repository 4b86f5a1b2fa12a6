"""The pose row: one float64 row per sample, shared by the kernel, POSE.csv and the stream.

Columns (world frame of the tare: z up, x where the hand moves when the elbow flexes; m, deg):
the POSE.csv contract first (the arm's columns, then each sensor's orientation q1, q2: sensor
frame to world, Hamilton (w, x, y, z), unit, w >= 0), then the frame matrices E1, E2 (sensor to
world, row-major).
"""

#: the sensors in order (sensor 1 on the upper arm, sensor 2 on the forearm) and their axes, as
#: the config, the dumps and the stream's meta name them
SENSORS = ("upper_arm", "forearm")
AXES = "xyz"

ARM_COLUMNS = [
    "t", "elbow_deg",
    "upper_x", "upper_y", "upper_z",        # unit vector shoulder -> elbow
    "fore_x", "fore_y", "fore_z",           # unit vector elbow -> wrist
    "sensor1_x", "sensor1_y", "sensor1_z",  # upper-arm sensor position, m
    "shoulder_x", "shoulder_y", "shoulder_z",
    "elbow_x", "elbow_y", "elbow_z",
    "wrist_x", "wrist_y", "wrist_z",
    "flags",                                # armcapd.flags bit mask (integer)
]
Q_COLUMNS = [f"q{s}_{c}" for s in (1, 2) for c in "wxyz"]
CSV_COLUMNS = ARM_COLUMNS + Q_COLUMNS
E_COLUMNS = [f"E{s}_{r}{c}" for s in (1, 2) for r in range(3) for c in range(3)]
COLUMNS = CSV_COLUMNS + E_COLUMNS
WIDTH = len(COLUMNS)
COL = {name: i for i, name in enumerate(COLUMNS)}

# slices of the vectors the stream publishes
T, ELBOW, FLAGS = COL["t"], COL["elbow_deg"], COL["flags"]
UPPER = slice(COL["upper_x"], COL["upper_x"] + 3)
FORE = slice(COL["fore_x"], COL["fore_x"] + 3)
SENSOR1 = slice(COL["sensor1_x"], COL["sensor1_x"] + 3)
SHOULDER = slice(COL["shoulder_x"], COL["shoulder_x"] + 3)
ELBOW_POS = slice(COL["elbow_x"], COL["elbow_x"] + 3)
WRIST = slice(COL["wrist_x"], COL["wrist_x"] + 3)
Q1 = slice(COL["q1_w"], COL["q1_w"] + 4)
Q2 = slice(COL["q2_w"], COL["q2_w"] + 4)
E1 = slice(COL["E1_00"], COL["E1_00"] + 9)
E2 = slice(COL["E2_00"], COL["E2_00"] + 9)

# POSE.csv: the one formatting of a pose row, shared by `armcapd process` and `armcapd tail`
CSV_HEADER = ",".join(CSV_COLUMNS)
_CSV_ROW = ",".join("%d" if c == "flags" else "%.6f" for c in CSV_COLUMNS)
_N_CSV = len(CSV_COLUMNS)


def format_csv_row(row) -> str:
    """One POSE.csv line (no newline) of a pose row (its first ``len(CSV_COLUMNS)`` values):
    every cell ``%.6f`` (undefined ones ``nan``), ``flags`` an integer."""
    return _CSV_ROW % tuple(row[:_N_CSV])


def write_csv(f, rows, header: bool = True):
    """Write pose rows ((n, >= len(CSV_COLUMNS)) array or iterable of rows) to the text file ``f``."""
    if header:
        f.write(CSV_HEADER + "\n")
    for r in rows:
        f.write(format_csv_row(r) + "\n")
