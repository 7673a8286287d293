*KEYWORD
*TITLE
Taylor bar (spg-jax taylor_bar scene, preset quick), units mm ms kg
*CONTROL_UNITS
mm,ms,kg,k
*CONTROL_TERMINATION
0.08
*CONTROL_TIMESTEP
0.0,0.9
*DATABASE_BINARY_D3PLOT
0.01
*INCLUDE
taylor_bar_mesh.k
*PART
copper bar
1,1,1,1
*SECTION_SOLID_SPG
$ secid, elform
1,47
$ dx, dy, dz, ispline, kernel, unused, smstep
1.6,1.6,1.6,0,0,0,0
$ idam, fs (blank: no failure), stretch
1
*MAT_JOHNSON_COOK
$ mid, ro (kg/mm3), g (GPa), e, pr
1,8.930000000000001e-06,43.333333333333336
$ a, b, n, c, m, tm, tr, epso (1/ms)
0.4,0.1,1.0,0.0,1.0,1356.0,293.15,0.001
$ cp (mm2/(ms2 K) = J/(kg K)), pc, spall, it
385.0,0.0,2.0,1

*EOS_LINEAR_POLYNOMIAL
$ eosid, c0, c1 (bulk modulus, GPa)
1,0.0,130.0
*INITIAL_VELOCITY_GENERATION
$ id (part), styp (2: part), omega, vx, vy, vz (mm/ms = m/s)
1,2,0.0,0.0,0.0,-227.0
0.0,0.0,0.0,0.0,0.0,0.0
*RIGIDWALL_PLANAR
$ nsid (0: all nodes)
0
$ xt, yt, zt, xh, yh, zh, fric
0.0,0.0,0.0,0.0,0.0,1.0,0.0
*BOUNDARY_SPC_SET
$ the impact-face roller: z held, free radial sliding
1,0,0,0,1,0,0,0
*END
