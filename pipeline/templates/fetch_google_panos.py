"""Fetch the Google Street View imagery of this release (not redistributable, so not included).

Usage: GOOGLE_MAPS_API_KEY=... python fetch_google_panos.py [--out images] [--size 640x640] [--fov 90]

Reads google_panos.csv (pano_id, source_pano_id, lat, lon, pano_lat, pano_lon,
heading_deg, capture_date) and saves one Street View Static API image per
(pano, view): front, right, rear and left, relative to the route heading.
Pano ids change over time; when one is gone the script falls back to the
coordinates. Your use must follow Google's terms.
"""
import argparse
import csv
import os
import sys
import time
import urllib.parse
import urllib.request
from pathlib import Path

API = "https://maps.googleapis.com/maps/api/streetview"
VIEWS = {"front": 0, "right": 90, "rear": 180, "left": 270}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="images")
    ap.add_argument("--size", default="640x640")
    ap.add_argument("--fov", type=int, default=90)
    args = ap.parse_args()
    key = os.environ.get("GOOGLE_MAPS_API_KEY")
    if not key:
        sys.exit("Set GOOGLE_MAPS_API_KEY to a key with the Street View Static API enabled.")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with open(Path(__file__).with_name("google_panos.csv"), newline="", encoding="utf-8") as fh:
        for row in csv.DictReader(fh):
            for view, offset in VIEWS.items():
                target = out / f"{row['pano_id']}_{view}.jpg"
                if target.exists():
                    continue
                heading = (float(row["heading_deg"]) + offset) % 360
                q = {"size": args.size, "fov": args.fov, "heading": heading, "key": key}
                if row["source_pano_id"]:
                    q["pano"] = row["source_pano_id"]
                else:
                    q["location"] = f"{row['lat']},{row['lon']}"
                with urllib.request.urlopen(API + "?" + urllib.parse.urlencode(q), timeout=60) as r:
                    target.write_bytes(r.read())
                time.sleep(0.02)


if __name__ == "__main__":
    main()
