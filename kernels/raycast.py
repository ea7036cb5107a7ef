"""Ray-casting kernels of the synthetic world: object posing, pinhole camera rendering (Lambertian + sky + hard
shadows + procedural ground texture) and a spinning LiDAR, all against two ``wp.Mesh`` (static, dynamic).

Convention:
    world = the scene's global frame (z up). Cameras are given as ``kinv`` (inverse intrinsics), ``rot`` (camera ->
    world rotation, OpenCV camera axes) and ``origin`` (camera centre in world); pixel ``(u, v)`` of camera ``c`` is the
    flat index ``offsets[c] + v * widths[c] + u`` and its ray goes through the pixel centre (integer coordinates) or,
    with supersampling ``ss``, through the ``ss x ss`` sub-pixel centres ``u + (i + 0.5)/ss - 0.5``.
    Face arrays are indexed by the face index a ray query returns. Instance ids: ``d_inst[face]``; static faces
    and misses give -1. Both ray kernels take the nearest of the two meshes' hits through :func:`nearest_hit`.
    No bounds checks: callers validate.
"""
import warp as wp

# one thread per launched item, no grid-stride loop (Warp's lean launch: fewer registers and instructions a thread)
wp.set_module_options({"default_grid_stride": False})

MAT_ASPHALT = wp.constant(1)
MAT_SIDEWALK = wp.constant(3)
MAT_GRASS = wp.constant(4)
MAT_FOLIAGE = wp.constant(5)
MAT_GLASS = wp.constant(6)
MAT_BUILDING = wp.constant(8)
MAT_LAMP = wp.constant(10)  # lit lamps: their albedo is emitted, whatever the sun and shadows


@wp.kernel
def pose_vertices(
    local: wp.array(dtype=wp.vec3),  # [V] object-frame vertices
    vobj: wp.array(dtype=wp.int32),  # [V] object of each vertex
    centers: wp.array(dtype=wp.vec3),  # [M] world box centres
    yaws: wp.array(dtype=wp.float32),  # [M]
    out: wp.array(dtype=wp.vec3),  # [V] world vertices
):
    i = wp.tid()
    o = vobj[i]
    p = local[i]
    c = wp.cos(yaws[o])
    s = wp.sin(yaws[o])
    out[i] = wp.vec3(c * p[0] - s * p[1], s * p[0] + c * p[1], p[2]) + centers[o]


@wp.func
def hash01(ix: int, iy: int) -> float:
    h = wp.uint32(ix) * wp.uint32(374761393) + wp.uint32(iy) * wp.uint32(668265263)
    h = (h ^ (h >> wp.uint32(13))) * wp.uint32(1274126177)
    h = h ^ (h >> wp.uint32(16))
    return float(h & wp.uint32(16777215)) / 16777216.0


@wp.func
def value_noise(x: float, y: float) -> float:
    fx = wp.floor(x)
    fy = wp.floor(y)
    ix = int(fx)
    iy = int(fy)
    tx = x - fx
    ty = y - fy
    tx = tx * tx * (3.0 - 2.0 * tx)
    ty = ty * ty * (3.0 - 2.0 * ty)
    a = hash01(ix, iy)
    b = hash01(ix + 1, iy)
    c = hash01(ix, iy + 1)
    d = hash01(ix + 1, iy + 1)
    return wp.lerp(wp.lerp(a, b, tx), wp.lerp(c, d, tx), ty)


@wp.func
def sky_color(d: wp.vec3, sun_dir: wp.vec3, sun_col: wp.vec3, zen: wp.vec3, hor: wp.vec3) -> wp.vec3:
    if d[2] < 0.0:
        return hor * 0.8
    t = wp.sqrt(d[2])
    col = wp.lerp(hor, zen, t)
    cs = wp.dot(d, sun_dir)
    if cs > 0.9995:
        col = col + sun_col * 4.0
    elif cs > 0.99:
        col = col + sun_col * (0.25 * (cs - 0.99) / 0.0095)
    return col


@wp.func
def fract(x: float) -> float:
    return x - wp.floor(x)


@wp.func
def shade_albedo(mat: int, base: wp.vec3, p: wp.vec3, n: wp.vec3, d: wp.vec3, sky_refl: wp.vec3) -> wp.vec3:
    alb = base
    if mat == MAT_ASPHALT:
        g = 0.78 + 0.3 * value_noise(p[0] * 1.5, p[1] * 1.5) + 0.16 * (hash01(int(wp.floor(p[0] * 25.0)), int(wp.floor(p[1] * 25.0))) - 0.5)
        alb = base * g
    elif mat == MAT_SIDEWALK:
        alb = base * (0.85 + 0.25 * value_noise(p[0] * 3.0, p[1] * 3.0))
    elif mat == MAT_GRASS:
        alb = base * (0.6 + 0.8 * value_noise(p[0] * 0.4, p[1] * 0.4))
    elif mat == MAT_FOLIAGE:
        alb = base * (0.7 + 0.6 * hash01(int(wp.floor(p[0] * 4.0)), int(wp.floor(p[1] * 4.0 + p[2] * 4.0))))
    elif mat == MAT_BUILDING:
        if wp.abs(n[2]) < 0.5 and p[2] > 1.0:
            h = p[0] * (-n[1]) + p[1] * n[0]
            if fract(p[2] / 3.2) > 0.35 and fract(p[2] / 3.2) < 0.85 and fract(h / 2.8) > 0.25 and fract(h / 2.8) < 0.8:
                alb = wp.vec3(0.05, 0.06, 0.08) + sky_refl * 0.25
    elif mat == MAT_GLASS:
        alb = base + sky_refl * 0.2
    return alb


@wp.struct
class RayHit:
    """Nearest hit of one ray against the static and the dynamic mesh (see :func:`nearest_hit`)."""

    hit: int  # 1 = either mesh was hit within tmax
    t: float  # ray parameter of the nearest hit; tmax on a miss
    n: wp.vec3  # geometric normal of the hit face (not flipped towards the ray); +z on a miss
    face: int  # face index in the mesh that was hit; -1 on a miss
    dyn: int  # 1 = the dynamic mesh gave the nearest hit, 0 = the static mesh (or a miss)
    mat: int  # material of the hit face; 0 on a miss
    inst: int  # instance id d_inst[face] on a dynamic hit; -1 on a static hit or a miss


@wp.func
def nearest_hit(
    static_mesh: wp.uint64,
    dyn_mesh: wp.uint64,
    s_mat: wp.array(dtype=wp.int32),  # [Fs]
    d_mat: wp.array(dtype=wp.int32),  # [Fd]
    d_inst: wp.array(dtype=wp.int32),  # [Fd]
    o: wp.vec3,
    d: wp.vec3,
    tmax: float,
) -> RayHit:
    """Cast ray ``o + t d`` (``0 <= t <= tmax``) against both meshes and keep the closer hit.

    Convention: on a tie the static mesh wins (the dynamic hit must be strictly closer).
    """
    qs = wp.mesh_query_ray(static_mesh, o, d, tmax)
    qd = wp.mesh_query_ray(dyn_mesh, o, d, tmax)
    h = RayHit()
    h.hit = int(0)
    h.t = float(tmax)
    h.n = wp.vec3(0.0, 0.0, 1.0)
    h.face = int(-1)
    h.dyn = int(0)
    h.mat = int(0)
    h.inst = int(-1)
    if qs.result:
        h.hit = 1
        h.t = qs.t
        h.n = qs.normal
        h.face = qs.face
        h.mat = s_mat[qs.face]
    if qd.result:
        if qd.t < h.t:
            h.hit = 1
            h.t = qd.t
            h.n = qd.normal
            h.face = qd.face
            h.dyn = 1
            h.mat = d_mat[qd.face]
            h.inst = d_inst[qd.face]
    return h


@wp.func
def hit_color(h: RayHit, s_color: wp.array(dtype=wp.vec3), d_color: wp.array(dtype=wp.vec3)) -> wp.vec3:
    """Base colour of the face ``h`` hit (from whichever mesh gave it); black on a miss."""
    if h.hit == 0:
        return wp.vec3(0.0, 0.0, 0.0)
    if h.dyn == 1:
        return d_color[h.face]
    return s_color[h.face]


@wp.kernel
def render_rays(
    static_mesh: wp.uint64,
    dyn_mesh: wp.uint64,
    s_color: wp.array(dtype=wp.vec3),  # [Fs]
    s_mat: wp.array(dtype=wp.int32),  # [Fs]
    d_color: wp.array(dtype=wp.vec3),  # [Fd]
    d_mat: wp.array(dtype=wp.int32),  # [Fd]
    d_inst: wp.array(dtype=wp.int32),  # [Fd]
    kinv: wp.array(dtype=wp.mat33),  # [N]
    rot: wp.array(dtype=wp.mat33),  # [N] camera -> world
    origin: wp.array(dtype=wp.vec3),  # [N]
    widths: wp.array(dtype=wp.int32),  # [N]
    offsets: wp.array(dtype=wp.int32),  # [N + 1]
    n_cams: int,
    ss: int,
    sun_dir: wp.vec3,
    sun_col: wp.vec3,
    sky_zen: wp.vec3,
    sky_hor: wp.vec3,
    ambient: float,
    gain: wp.vec3,
    inv_gamma: float,
    out_rgb: wp.array2d(dtype=wp.uint8),  # [P, 3]
    out_inst: wp.array(dtype=wp.int32),  # [P]
):
    i = wp.tid()
    cam = int(0)
    for c in range(n_cams):
        if i >= offsets[c + 1]:
            cam = c + 1
    local = i - offsets[cam]
    w = widths[cam]
    pu = float(local % w)
    pv = float(local / w)
    K = kinv[cam]
    R = rot[cam]
    o = origin[cam]
    acc = wp.vec3(0.0, 0.0, 0.0)
    inst_c = int(-1)
    mid = ss / 2
    tmax = 2000.0
    for sy in range(ss):
        for sx in range(ss):
            du = (float(sx) + 0.5) / float(ss) - 0.5
            dv = (float(sy) + 0.5) / float(ss) - 0.5
            dc = K * wp.vec3(pu + du, pv + dv, 1.0)
            d = wp.normalize(R * dc)
            h = nearest_hit(static_mesh, dyn_mesh, s_mat, d_mat, d_inst, o, d, tmax)
            n = h.n
            col = wp.vec3(0.0, 0.0, 0.0)
            if h.hit == 1:
                if wp.dot(n, d) > 0.0:
                    n = -n
                p = o + d * h.t
                refl = d - n * (2.0 * wp.dot(d, n))
                sky_r = sky_color(refl, sun_dir, sun_col, sky_zen, sky_hor)
                alb = shade_albedo(h.mat, hit_color(h, s_color, d_color), p, n, d, sky_r)
                ndl = wp.dot(n, sun_dir)
                vis = float(0.0)
                if ndl > 0.0:
                    ps = p + n * 0.02
                    vis = 1.0
                    if wp.mesh_query_ray_anyhit(static_mesh, ps, sun_dir, 1000.0):
                        vis = 0.0
                    elif wp.mesh_query_ray_anyhit(dyn_mesh, ps, sun_dir, 1000.0):
                        vis = 0.0
                amb = sky_hor * (ambient * (0.65 + 0.35 * n[2]))
                col = wp.cw_mul(alb, amb + sun_col * (wp.max(ndl, 0.0) * vis))
                if h.mat == MAT_LAMP:
                    col = alb + col * 0.25
                fog = 1.0 - wp.exp(-h.t / 700.0)
                col = wp.lerp(col, sky_hor, fog)
            else:
                col = sky_color(d, sun_dir, sun_col, sky_zen, sky_hor)
            acc = acc + col
            if sy == mid and sx == mid:
                inst_c = h.inst
    acc = acc / float(ss * ss)
    acc = wp.cw_mul(acc, gain)
    for k in range(3):
        x = wp.clamp(acc[k], 0.0, 1.0)
        out_rgb[i, k] = wp.uint8(int(wp.pow(x, inv_gamma) * 255.0 + 0.5))
    out_inst[i] = inst_c


@wp.kernel
def lidar_rays(
    static_mesh: wp.uint64,
    dyn_mesh: wp.uint64,
    s_mat: wp.array(dtype=wp.int32),  # [Fs]
    d_mat: wp.array(dtype=wp.int32),  # [Fd]
    d_inst: wp.array(dtype=wp.int32),  # [Fd]
    reflectivity: wp.array(dtype=wp.float32),  # [n_materials]
    rot: wp.mat33,  # LiDAR -> world
    origin: wp.vec3,  # LiDAR centre in world
    inclinations: wp.array(dtype=wp.float32),  # [B]
    n_az: int,
    min_range: float,
    max_range: float,
    out_xyz: wp.array(dtype=wp.vec3),  # [B * n_az] world hit points
    out_intensity: wp.array(dtype=wp.float32),  # [B * n_az]
    out_inst: wp.array(dtype=wp.int32),  # [B * n_az]
    out_hit: wp.array(dtype=wp.int32),  # [B * n_az] 1 = valid return
):
    i = wp.tid()
    b = i / n_az
    a = i - b * n_az
    az = 6.283185307179586 * float(a) / float(n_az)
    el = inclinations[b]
    dl = wp.vec3(wp.cos(el) * wp.cos(az), wp.cos(el) * wp.sin(az), wp.sin(el))
    d = wp.normalize(rot * dl)
    h = nearest_hit(static_mesh, dyn_mesh, s_mat, d_mat, d_inst, origin, d, max_range)
    hit = h.hit
    if h.t < min_range:
        hit = 0
    out_hit[i] = hit
    out_inst[i] = wp.where(hit == 1, h.inst, -1)
    out_xyz[i] = origin + d * h.t
    cosi = wp.abs(wp.dot(h.n, d))
    out_intensity[i] = wp.where(hit == 1, wp.clamp(255.0 * reflectivity[h.mat] * (0.25 + 0.75 * cosi), 0.0, 255.0), 0.0)
