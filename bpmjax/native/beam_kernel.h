// The per-beam kernel of beam_loads.cc, included there once per instruction set (namespaces
// base and avx2).  Needs Args<T>, Mode and kBlock from beam_loads.cc.  No include guard: by design.

template <typename T>
struct V {
  T x, y, z;
};
template <typename T>
inline V<T> operator+(V<T> a, V<T> b) { return {a.x + b.x, a.y + b.y, a.z + b.z}; }
template <typename T>
inline V<T> operator-(V<T> a, V<T> b) { return {a.x - b.x, a.y - b.y, a.z - b.z}; }
template <typename T>
inline V<T> operator-(V<T> a) { return {-a.x, -a.y, -a.z}; }
template <typename T>
inline V<T> operator*(T s, V<T> a) { return {s * a.x, s * a.y, s * a.z}; }
template <typename T>
inline V<T> operator/(V<T> a, T s) { return {a.x / s, a.y / s, a.z / s}; }
template <typename T>
inline T dot(V<T> a, V<T> b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
template <typename T>
inline V<T> cross(V<T> a, V<T> b) { return {a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x}; }
template <typename T>
inline V<T> load3(const T* p) { return {p[0], p[1], p[2]}; }

// beams._ATAN_Q64 / _ATAN_Q32: atan(t) = t + t z Q(z), z = t^2, |t| <= tan(pi/8)
constexpr double kQ64[] = {-0.33333333333333337, 0.2000000000001009, -0.1428571428767295, 0.11111111222122698,
                           -0.09090911683368488, 0.07692323632052853, -0.06666210518415606, 0.05870948160002082,
                           -0.05144073179256513, 0.040727189825702906, -0.020807810698170226};
constexpr float kQ32[] = {-0.3333333181341924f, 0.1999955007591084f, -0.1426423255294967f, 0.10746298433482565f,
                          -0.06459376275820125f};
constexpr double kTanPi8 = 0.41421356237309503;
constexpr double kPi = 3.141592653589793;

template <typename T>
struct Coef;
template <>
struct Coef<double> {
  static constexpr const double* q = kQ64;
  static constexpr int n = 11;
};
template <>
struct Coef<float> {
  static constexpr const float* q = kQ32;
  static constexpr int n = 5;
};

template <typename T>
inline T atan2p(T y, T x) {
  T ax = std::fabs(x), ay = std::fabs(y);
  T big = std::max(ax, ay), small = std::min(ax, ay);
  T t = small / (big > T(0) ? big : T(1));
  bool reduce = t > T(kTanPi8);
  t = reduce ? (t - T(1)) / (t + T(1)) : t;
  T z = t * t;
  T q = Coef<T>::q[Coef<T>::n - 1];
  for (int k = Coef<T>::n - 2; k >= 0; --k) q = q * z + Coef<T>::q[k];
  T r = t + t * (z * q);
  r = reduce ? T(kPi / 4) + r : r;
  r = ay > ax ? T(kPi / 2) - r : r;
  r = std::copysign(T(1), x) < T(0) ? T(kPi) - r : r;  // signbit(x), in a form that vectorises
  return std::copysign(r, y);                            // r >= 0: -r where signbit(y)
}

template <typename T>
inline T tiny() { return std::sqrt(std::numeric_limits<T>::min()); }

template <typename T>
inline V<T> rotate(T qw, V<T> qv, V<T> v) {
  V<T> t = T(2) * cross(qv, v);
  return v + qw * t + cross(qv, t);
}

template <typename T>
struct End {
  V<T> t, c, theta;
  T s, d, angle, f;
  bool ok;
};

template <typename T>
inline End<T> make_end(V<T> n, V<T> t) {
  End<T> e;
  e.t = t;
  e.c = cross(n, t);
  T s2 = dot(e.c, e.c);
  e.s = s2 > tiny<T>() ? std::sqrt(s2) : T(0);
  e.d = dot(n, t);
  e.angle = atan2p(e.s, e.d);
  e.ok = e.s > T(1e-7) * (T(1) + std::fabs(e.d));
  e.f = e.ok ? e.angle / e.s : T(1) / e.d;
  e.theta = e.f * e.c;
  return e;
}

template <typename T>
struct Transport {
  V<T> p, w, u, wu, wwu;
  T A, B, A_den, B_den, dA_den, dB_den, den;
};

template <typename T>
inline Transport<T> transport(const End<T>& e, V<T> u) {
  Transport<T> r;
  r.w = -e.theta;
  r.u = u;
  T a2 = dot(e.theta, e.theta);
  bool taylor = a2 < T(1e-8);
  r.den = taylor ? T(1) : a2;
  T rr = std::sqrt(e.s * e.s + e.d * e.d);
  T sin_a = e.s / rr;
  T omc = e.d > T(0) ? e.s * e.s / (rr * (rr + e.d)) : (rr - e.d) / rr;
  T a = taylor ? T(1) : e.angle;
  r.A = taylor ? T(1) - a2 / T(6) : sin_a / a;
  r.B = taylor ? T(0.5) - a2 / T(24) : omc / r.den;
  r.A_den = r.A * r.den;
  r.B_den = r.B * r.den;
  r.dA_den = taylor ? T(-1.0 / 6.0) : T(0.5) * ((T(1) - r.B_den) - r.A);
  r.dB_den = taylor ? T(-1.0 / 24.0) : T(0.5) * r.A - r.B;
  r.wu = cross(r.w, u);
  r.wwu = cross(r.w, r.wu);
  r.p = u + r.A * r.wu + r.B * r.wwu;
  return r;
}

template <typename T>
inline void transport_vjp(V<T> g, V<T> m, const Transport<T>& tr, V<T>* G, V<T>* du) {
  T k = T(2) * (tr.dA_den * dot(g, tr.wu) + tr.dB_den * dot(g, tr.wwu));
  V<T> dw_num = k * tr.w + tr.A_den * cross(tr.u, g) + tr.B_den * (cross(tr.wu, g) + cross(tr.u, cross(g, tr.w)));
  *G = (tr.den * m - dw_num) / tr.den;
  *du = g - tr.A * cross(tr.w, g) + tr.B * cross(tr.w, cross(tr.w, g));
}

template <typename T>
inline void end_vjp(V<T> G, const End<T>& e, V<T> n, V<T>* dn, V<T>* dt) {
  T Gc = dot(G, e.c);
  T h = e.s * e.s + e.d * e.d;
  T g = e.ok ? (e.d / h - e.f) / (e.s * e.s) : T(0);
  T kd = e.ok ? -Gc / h : -Gc / (e.d * e.d);
  V<T> Vv = e.f * G + (g * Gc) * e.c;
  *dn = cross(e.t, Vv) + kd * e.t;
  *dt = cross(Vv, n) + kd * n;
}

// One beam b: its loads on i (force f, torque ti) and on j (force -f, torque tj), its new damage and
// its weighted energy.  Straight-line code (conditionals as selects) so that the loop over a block of
// beams in beam_range vectorises.
// a block's particle data, gathered: quaternions and positions of the ends i and j
template <typename T>
struct Gathered {
  T qi[4][kBlock], qj[4][kBlock], xi[3][kBlock], xj[3][kBlock];
};

template <typename T>
XLA_FFI_ATTRIBUTE_ALWAYS_INLINE inline void one_beam(const Args<T>& a, const Gathered<T>& g, int k, int64_t b,
                                                     T (*__restrict out)[kBlock]) {
  V<T> qvi{g.qi[1][k], g.qi[2][k], g.qi[3][k]}, qvj{g.qj[1][k], g.qj[2][k], g.qj[3][k]};
  const T qwi = g.qi[0][k], qwj = g.qj[0][k];
  V<T> ti = rotate(qwi, qvi, load3(a.axis_i + 3 * b));
  V<T> tj = rotate(qwj, qvj, load3(a.axis_j + 3 * b));
  V<T> ui = rotate(qwi, qvi, load3(a.perp_i + 3 * b));
  V<T> uj = rotate(qwj, qvj, load3(a.perp_j + 3 * b));
  V<T> chord = V<T>{g.xj[0][k], g.xj[1][k], g.xj[2][k]} - V<T>{g.xi[0][k], g.xi[1][k], g.xi[2][k]};
  T l2 = dot(chord, chord);
  T length = l2 > tiny<T>() ? std::sqrt(l2) : T(0);
  T l_safe = length > T(0) ? length : T(1);
  V<T> n = chord / l_safe;
  T L0 = a.L0[b];
  T strain = (length - L0) / L0;

  End<T> ei = make_end(n, ti), ej = make_end(n, tj);
  Transport<T> tri = transport(ei, ui), trj = transport(ej, uj);
  V<T> pxp = cross(tri.p, trj.p);
  T y = dot(n, pxp), z = dot(tri.p, trj.p);
  T twist = atan2p(y, z);

  // breakage measure (beams._breakage); the damage and the weight 1 - damage are the caller's
  V<T> th_i = ei.theta, th_j = ej.theta;
  T tw2 = a.twist_flag * (twist * twist);
  T ti2 = dot(th_i, th_i) + tw2, tj2 = dot(th_j, th_j) + tw2;
  T mx = std::max(ti2, tj2);
  T ang = mx > T(0) ? std::sqrt(mx) : T(0);
  T tension = std::max(strain, T(0)) / a.eps_th[b];
  T p = tension * tension + ang / a.ang_th[b];

  T dL = strain * L0;
  T bend = (th_i.x * th_i.x + th_i.x * th_j.x + th_j.x * th_j.x) + (th_i.y * th_i.y + th_i.y * th_j.y + th_j.y * th_j.y) +
           (th_i.z * th_i.z + th_i.z * th_j.z + th_j.z * th_j.z);
  T ka = a.axial[b], kbend = a.bending[b], kt = a.torsion[b];
  T u = T(0.5) * ka * dL * dL + T(2) * kbend * bend + T(0.5) * kt * twist * twist;

  // the loads of weight 1: every one is linear in the weight, which the caller applies
  T axial = ka * dL;
  T kb = kbend;
  T a_tw = kt * twist / (y * y + z * z);
  V<T> dn = (a_tw * z) * pxp;
  V<T> g_pi = (a_tw * z) * cross(trj.p, n) - (a_tw * y) * trj.p;
  V<T> g_pj = (a_tw * z) * cross(n, tri.p) - (a_tw * y) * tri.p;
  V<T> Gi, g_ui, Gj, g_uj;
  transport_vjp(g_pi, (T(4) * kb) * th_i + (T(2) * kb) * th_j, tri, &Gi, &g_ui);
  transport_vjp(g_pj, (T(2) * kb) * th_i + (T(4) * kb) * th_j, trj, &Gj, &g_uj);
  V<T> dn_i, g_ti, dn_j, g_tj;
  end_vjp(Gi, ei, n, &dn_i, &g_ti);
  end_vjp(Gj, ej, n, &dn_j, &g_tj);
  dn = dn + dn_i + dn_j;
  T dnn = dot(dn, n);
  V<T> f_i = axial * n + (dn - dnn * n) / l_safe;
  V<T> tau_i = cross(g_ti, ti) + cross(g_ui, ui);
  V<T> tau_j = cross(g_tj, tj) + cross(g_uj, uj);
  out[0][k] = f_i.x; out[1][k] = f_i.y; out[2][k] = f_i.z;
  out[3][k] = tau_i.x; out[4][k] = tau_i.y; out[5][k] = tau_i.z;
  out[6][k] = tau_j.x; out[7][k] = tau_j.y; out[8][k] = tau_j.z;
  out[9][k] = u;
  out[10][k] = p;
}

// beams [lo, hi): loads added into acc (N, 6: force, torque), energy returned (in double)
template <typename T>
double beam_range(const Args<T>& a, int64_t lo, int64_t hi, T* acc) {
  double energy = 0.0;
  Gathered<T> g;
  T out[11][kBlock];
  for (int64_t s = lo; s < hi; s += kBlock) {
    const int m = static_cast<int>(std::min<int64_t>(kBlock, hi - s));
    for (int k = 0; k < m; ++k) {
      const T* qi = a.quat + 4 * a.bi[s + k];
      const T* qj = a.quat + 4 * a.bj[s + k];
      const T* xi = a.pos + 3 * a.bi[s + k];
      const T* xj = a.pos + 3 * a.bj[s + k];
      for (int c = 0; c < 4; ++c) g.qi[c][k] = qi[c], g.qj[c][k] = qj[c];
      for (int c = 0; c < 3; ++c) g.xi[c][k] = xi[c], g.xj[c][k] = xj[c];
    }
#pragma GCC ivdep
    for (int k = 0; k < m; ++k) one_beam(a, g, k, s + k, out);
    for (int k = 0; k < m; ++k) {
      // damage and weight (beams.update_damage, effective_damage)
      const int64_t b = s + k;
      const T p = out[10][k];
      T D = a.damage[b];
      if (a.mode == kHard) {
        D = std::max(D, p >= T(1) ? T(1) : T(0));
      } else if (a.mode != kOff) {
        D = std::max(D, T(1) / (T(1) + std::exp(-(p - T(1)) / a.tau)));
      }
      a.damage_out[b] = D;
      const T eff = a.mode == kStraightThrough ? (D >= T(0.5) ? T(1) : T(0)) : D;
      const T w = T(1) - eff;
      T* ai = acc + 6 * a.bi[b];
      T* aj = acc + 6 * a.bj[b];
      T o[9];
      for (int c = 0; c < 9; ++c) o[c] = w * out[c][k];
      ai[0] += o[0]; ai[1] += o[1]; ai[2] += o[2];
      aj[0] -= o[0]; aj[1] -= o[1]; aj[2] -= o[2];
      ai[3] += o[3]; ai[4] += o[4]; ai[5] += o[5];
      aj[3] += o[6]; aj[4] += o[7]; aj[5] += o[8];
      energy += static_cast<double>(w * out[9][k]);
    }
  }
  return energy;
}

