// Forward kinematics of the tip, for the console's defaults only (the service does the real work):
// R_0 = I, R_i = R_(i-1) Ry(alpha_i) Rz(beta_i); O_m1 = l_0 X, O_m(i+1) = O_mi + l_i u_ix (docs/conventions.md).

function mul(a, b) {
  const out = [[0, 0, 0], [0, 0, 0], [0, 0, 0]];
  for (let r = 0; r < 3; r++) for (let c = 0; c < 3; c++) {
    out[r][c] = a[r][0] * b[0][c] + a[r][1] * b[1][c] + a[r][2] * b[2][c];
  }
  return out;
}

/** Joint centres O_m1..O_m7 in the world frame (m), from angles 6 x [alpha, beta] (rad) and the table (m). */
export function jointCentres(angles, lengths, table = 0) {
  let R = [[1, 0, 0], [0, 1, 0], [0, 0, 1]];
  let p = [lengths[0], 0, 0];
  const out = [[p[0] + table, p[1], p[2]]];
  for (let i = 0; i < 6; i++) {
    const [a, b] = angles[i];
    const ca = Math.cos(a), sa = Math.sin(a), cb = Math.cos(b), sb = Math.sin(b);
    const q = [[ca * cb, -ca * sb, sa], [sb, cb, 0], [-sa * cb, sa * sb, ca]];   // Ry(a) Rz(b)
    R = mul(R, q);
    p = [p[0] + lengths[i + 1] * R[0][0], p[1] + lengths[i + 1] * R[1][0], p[2] + lengths[i + 1] * R[2][0]];
    out.push([p[0] + table, p[1], p[2]]);
  }
  return out;
}

export function tipOf(angles, lengths, table = 0) {
  return jointCentres(angles, lengths, table)[6];
}
