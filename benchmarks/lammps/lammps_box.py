"""Runs the paper's box in LAMMPS (gran/hooke, wall/gran, nve/sphere, one rank, one thread).

The walls use wall/gran's `granular hooke` form (k_n, damping mass_velocity: F = -m_eff gamma v_n,
frictionless), the same law as the pair style's gran/hooke; the wheel's legacy `wall/gran hooke`
with NULL tangential parameters produced NaN coordinates at the first step.

Called by compare.py with the LAMMPS environment's Python:
    python lammps_box.py DATA STIFFNESS GAMMA_PP GAMMA_WALL DT STEPS EVERY BOX_EDGE SKIN OUT_JSON \
        [WARM_UP [GRAVITY]]

GAMMA_PP and GAMMA_WALL [1/s] are the damping rates of gran/hooke (F = -m_eff gamma v_n);
WARM_UP [s] of busy waiting right before the timed run, as before hybrid-dem's runs (default 0;
this environment does not have hybrid_dem: the same loop as `hybrid_dem.cli.warm_up`);
GRAVITY [m/s^2] along -z (`fix gravity`), default 0.
Prints nothing; writes the wall time of the run and the kinetic-energy series to OUT_JSON.
"""

import json
import sys
import time

import lammps

data, k, gpp, gw, dt, steps, every, edge, skin, out = sys.argv[1:11]
warm = float(sys.argv[11]) if len(sys.argv) > 11 else 0.0
gravity = float(sys.argv[12]) if len(sys.argv) > 12 else 0.0
wall = f"granular hooke {k} {gw} tangential linear_nohistory 0.0 0.0 damping mass_velocity"
lmp = lammps.lammps(cmdargs=["-log", "none", "-screen", "none", "-nocite"])
grav = f"fix grav all gravity {gravity} vector 0 0 -1" if gravity > 0 else ""
setup = f"""
units si
atom_style sphere
dimension 3
boundary f f f
newton off
comm_modify vel yes
read_data {data}
pair_style gran/hooke {k} NULL {gpp} NULL 0.0 0
pair_coeff * *
neighbor {skin} bin
neigh_modify delay 0 every 1 check yes
fix walls_x all wall/gran {wall} xplane 0.0 {edge}
fix walls_y all wall/gran {wall} yplane 0.0 {edge}
fix walls_z all wall/gran {wall} zplane 0.0 {edge}
fix integrate all nve/sphere
{grav}
timestep {dt}
compute rot all erotate/sphere
thermo_style custom step time ke c_rot
thermo_modify norm no
thermo {every}
"""
for line in setup.strip().splitlines():
    if line.strip():
        lmp.command(line)
series = []
# Run in chunks of THERMO_EVERY steps to sample the kinetic energy; the chunks skip LAMMPS's
# set-up and statistics (pre/post no), so their cost is that of the steps.
lmp.command("run 0")
series.append((lmp.get_thermo("time"), lmp.get_thermo("ke") + lmp.get_thermo("c_rot")))
end = time.perf_counter() + warm
while time.perf_counter() < end:
    pass
wall = 0.0
done = 0
while done < int(steps):
    n = min(int(every), int(steps) - done)
    t0 = time.perf_counter()
    lmp.command(f"run {n} pre no post no")
    wall += time.perf_counter() - t0
    done += n
    series.append((lmp.get_thermo("time"), lmp.get_thermo("ke") + lmp.get_thermo("c_rot")))
with open(out, "w") as f:
    json.dump({"wall_time": wall, "steps": done, "series": series, "version": lmp.version()}, f)
