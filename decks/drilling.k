*KEYWORD
*TITLE
friction drilling (spg-jax drilling scene, preset quick, sped up 100 x), units mm ms kg
*CONTROL_UNITS
mm,ms,kg,k
*CONTROL_TERMINATION
36.0
*CONTROL_TIMESTEP
$ dtinit, tssfac, isdo, tslimt, dt2ms (< 0: mass added where the step is below tssfac x |dt2ms|)
0.0,0.9,0,0.0,-0.001333333333333333
*DATABASE_BINARY_D3PLOT
3.0
*INCLUDE
drilling_mesh.k
*PART
AISI 304 sheet
1,1,1,1
*PART
tool
2,2,2
*SECTION_SOLID_SPG
1,47
$ dx, dy, dz, ispline, kernel, unused, smstep
1.6,1.6,1.6,0,1,0,30
$ idam, fs, stretch
1,0.4,1.0
*SECTION_SOLID
2,1
*MAT_JOHNSON_COOK
$ mid, ro (kg/mm3), g (GPa)
1,8.000000000000001e-06,74.8062015503876
$ a, b, n, c, m, tm, tr, epso (1/ms)
0.20500000000000002,1.0000000000000002,0.65,0.07,1.0,1673.0,293.15,0.001
$ cp, pc, spall, it
500.0,0.0,2.0,1

*EOS_LINEAR_POLYNOMIAL
$ eosid, c0, c1 (bulk modulus, GPa)
1,0.0,153.17460317460316
*MAT_RIGID
$ mid, ro, e (GPa), pr
2,7.85e-06,210.0,0.3
*BOUNDARY_SPC_SET
$ the clamped rim
1,0,1,1,1,0,0,0
*BOUNDARY_PRESCRIBED_MOTION_RIGID
$ pid, dof (3: z), vad (0: velocity), lcid, sf (mm/ms)
2,3,0,1,-0.16666999999999998
*BOUNDARY_PRESCRIBED_MOTION_RIGID
$ pid, dof (7: rotation about z), vad, lcid, sf (rad/ms)
2,7,0,1,31.41592653589793
*DEFINE_CURVE
1
0.0,1.0
360.00000000000006,1.0
*CONTACT_AUTOMATIC_NODES_TO_SURFACE
$ ssid, msid, sstyp, mstyp (part 1 on part 2)
1,2,3,3
$ fs, fd, dc
0.2,0.2,0.0

*END
