// The traversals and leaf tests of diffhall/_search.cpp, included there once per
// instruction set (no standard headers here: it is included inside a namespace that
// defines MulAdd). Each sum of a product is a MulAdd where XLA fuses it into one
// (LLVM fuses a sum with the product that is its first operand, else its second).


template <typename T>
inline T Dot(const T* a, const T* b) {
  return MulAdd(a[2], b[2], MulAdd(a[0], b[0], a[1] * b[1]));
}

template <typename T>
inline void Cross(const T* a, const T* b, T* out) {
  out[0] = MulAdd(a[1], b[2], -(a[2] * b[1]));
  out[1] = MulAdd(a[2], b[0], -(a[0] * b[2]));
  out[2] = MulAdd(a[0], b[1], -(a[1] * b[0]));
}

// intersect.sphere_roots: both roots and whether they exist
template <typename T>
inline bool SphereRoots(const T* row, const T* o, const T* d, T& t0, T& t1) {
  const T oc[3] = {o[0] - row[0], o[1] - row[1], o[2] - row[2]};
  const T b = Dot(oc, d);
  const T c = MulAdd(-row[3], row[3], Dot(oc, oc));
  const T disc = MulAdd(b, b, -c);
  const T s = disc > 0 ? std::sqrt(disc) : T(0);
  t0 = -b - s;
  t1 = -b + s;
  return disc >= 0;
}

// intersect.triangle_root: the root t and whether it lies on the triangle
template <typename T>
inline bool TriangleRoot(const T* row, const T* o, const T* d, T in_plane2, T& t) {
  const T* v0 = row;
  const T* e1 = row + 3;
  const T* e2 = row + 6;
  T p[3], q[3];
  Cross(d, e2, p);
  const T det = Dot(e1, p);
  const bool in_plane = det * det <= in_plane2 * (Dot(e1, e1) * Dot(e2, e2));
  const T inv = det != 0 ? T(1) / det : T(0);
  const T s[3] = {o[0] - v0[0], o[1] - v0[1], o[2] - v0[2]};
  const T b1 = Dot(s, p) * inv;
  Cross(s, e1, q);
  const T b2 = Dot(d, q) * inv;
  t = Dot(e2, q) * inv;
  return !in_plane && b1 >= 0 && b2 >= 0 && b1 + b2 <= 1;
}

// the nearest root at t > 0, inf if none (intersect._sphere_first_root and
// _triangle_first_root)
template <typename T>
inline T FirstRoot(int64_t kind, const T* row, const T* o, const T* d, T in_plane2) {
  const T inf = std::numeric_limits<T>::infinity();
  if (kind == kSphere) {
    T t0, t1;
    const bool ok = SphereRoots(row, o, d, t0, t1);
    const T t = t0 > 0 ? t0 : t1;
    return ok && t > 0 ? t : inf;
  }
  T t;
  const bool ok = TriangleRoot(row, o, d, in_plane2, t);
  return ok && t > 0 ? t : inf;
}

// crossings strictly between 0 and t_max (intersect._sphere_crossings and
// _triangle_crossings)
template <typename T>
inline T Crossings(int64_t kind, const T* row, const T* o, const T* d, T t_max, T in_plane2) {
  if (kind == kSphere) {
    T t0, t1;
    const bool ok = SphereRoots(row, o, d, t0, t1) && t1 > t0;
    return T(ok && t0 > 0 && t0 < t_max) + T(ok && t1 > 0 && t1 < t_max);
  }
  T t;
  const bool ok = TriangleRoot(row, o, d, in_plane2, t);
  return T(ok && t > 0 && t < t_max);
}

// bvh._meets: whether the ray meets the node's box between 0 and t_limit, and where
// it enters it
template <typename T>
inline bool Enters(const T* row, const T* o, const T* inv_d, T t_limit, T& entry) {
  T near_ = -std::numeric_limits<T>::infinity();
  T far_ = std::numeric_limits<T>::infinity();
  for (int k = 0; k < 3; ++k) {
    const T t1 = (row[k] - o[k]) * inv_d[k];
    const T t2 = (row[3 + k] - o[k]) * inv_d[k];
    near_ = std::max(near_, std::min(t1, t2));
    far_ = std::min(far_, std::max(t1, t2));
  }
  entry = near_;
  return row[0] <= row[3] && far_ >= std::max(near_, T(0)) && near_ <= t_limit;
}

template <typename T>
inline void InverseDirection(const T* d, T* inv_d) {
  for (int k = 0; k < 3; ++k) inv_d[k] = T(1) / (d[k] == 0 ? T(1e-30) : d[k]);
}

// The traversals test a node's children where bvh.py's test each node as they come
// to it: the same tests, fewer steps. The nearest hit is the nearest of all hits
// whatever the order its boxes are visited in (a box is left out only where it lies
// beyond the nearest hit so far, and of equal roots the smaller index wins), so it
// goes to the child the ray enters first. The crossings visit the leaves in bvh.py's
// order (root, left subtree, right subtree), so that a ray stops after the same two
// opaque crossings.

constexpr int kStack = 64;  // more than a hierarchy's depth (a node number is an int32)

template <typename T>
inline void NearestOne(const Tree& tree, const T* table, const T* o, const T* d, T in_plane2,
                       T& t_out, int32_t& i_out) {
  T inv_d[3];
  InverseDirection(d, inv_d);
  int32_t best = -1;
  T t_best = std::numeric_limits<T>::infinity();
  int32_t stack[kStack];
  T entries[kStack];
  int top = 0;
  T entry;
  int32_t node = Enters(table + tree.cols, o, inv_d, t_best, entry) ? 1 : 0;
  while (node != 0) {
    if (node >= tree.first_leaf) {
      const T* row = table + node * tree.cols;
      const T* ids = row + kBox + tree.leaf_size * tree.width;
      for (int64_t j = 0; j < tree.leaf_size; ++j) {
        const int32_t i = static_cast<int32_t>(ids[j]);
        if (i < 0) continue;
        const T t = FirstRoot(tree.kind, row + kBox + j * tree.width, o, d, in_plane2);
        if (t < t_best || (t == t_best && i < best)) {
          t_best = t;
          best = i;
        }
      }
    } else {
      int32_t near_child = 2 * node, far_child = 2 * node + 1;
      T near_entry, far_entry;
      const bool near_met =
          Enters(table + near_child * tree.cols, o, inv_d, t_best, near_entry);
      const bool far_met = Enters(table + far_child * tree.cols, o, inv_d, t_best, far_entry);
      if (near_met && far_met) {
        if (far_entry < near_entry) {
          std::swap(near_child, far_child);
          std::swap(near_entry, far_entry);
        }
        stack[top] = far_child;
        entries[top] = far_entry;
        ++top;
        node = near_child;
        continue;
      }
      if (near_met || far_met) {
        node = near_met ? near_child : far_child;
        continue;
      }
    }
    node = 0;
    while (top > 0) {
      --top;
      if (entries[top] <= t_best) {
        node = stack[top];
        break;
      }
    }
  }
  t_out = t_best;
  i_out = best;
}

template <typename T>
inline void CrossingsOne(const Tree& tree, const T* table, const T* o, const T* d, T t_max,
                         const T* opaque, int64_t groups, T in_plane2, T* counts) {
  T inv_d[3];
  InverseDirection(d, inv_d);
  std::fill(counts, counts + groups, T(0));
  // nothing lies strictly between 0 and a t_max of 0 (a shadow ray of a ray that hit
  // nothing), and the traversal in JAX finds nothing there either
  if (!(t_max > 0)) return;
  T dark = 0;
  int32_t stack[kStack];
  int top = 0;
  T entry;
  int32_t node = Enters(table + tree.cols, o, inv_d, t_max, entry) ? 1 : 0;
  while (node != 0) {
    if (node >= tree.first_leaf) {
      const T* row = table + node * tree.cols;
      const T* ids = row + kBox + tree.leaf_size * tree.width;
      for (int64_t j = 0; j < tree.leaf_size; ++j) {
        const int32_t group = static_cast<int32_t>(ids[j]);
        if (group < 0 || group >= groups) continue;
        const T crossed =
            Crossings(tree.kind, row + kBox + j * tree.width, o, d, t_max, in_plane2);
        counts[group] += crossed;
        dark += crossed * opaque[group];
      }
      if (dark >= 2) break;
    } else {
      const int32_t left = 2 * node, right = 2 * node + 1;
      const bool left_met = Enters(table + left * tree.cols, o, inv_d, t_max, entry);
      const bool right_met = Enters(table + right * tree.cols, o, inv_d, t_max, entry);
      if (left_met) {
        if (right_met) stack[top++] = right;
        node = left;
        continue;
      }
      if (right_met) {
        node = right;
        continue;
      }
    }
    node = top > 0 ? stack[--top] : 0;
  }
}
