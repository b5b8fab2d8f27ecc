// Rows of up to four parts stacked into y, one dispatch (layout.rs's concat_rows):
// y[row0 + r, c] = x_i[r - first_i, c] for the part i whose rows hold r, r < rows; with
// MAPS, each part is a [cols, n_i] map whose columns are its rows (its tokens):
// y[row0 + r, c] = x_i[c, r - first_i] (layout.rs's concat_tokens).
// One invocation per element, or per four as copy.wgsl (not with MAPS): every count is
// then in fours. Parts past the last given start at `rows` (never read). Defines: T, as
// copy.wgsl; MAPS: bool.

struct Params {
    cols: u32,
    rows: u32,    // rows of all the parts together
    row0: u32,    // y's row of the first part's first
    first1: u32,  // the first row of parts 1, 2 and 3, counted from part 0's
    first2: u32,
    first3: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x0: array<T>;
@group(0) @binding(2) var<storage, read> x1: array<T>;
@group(0) @binding(3) var<storage, read> x2: array<T>;
@group(0) @binding(4) var<storage, read> x3: array<T>;
@group(0) @binding(5) var<storage, read_write> y: array<T>;

// Where row r (of n in the part) and column c of a part are.
fn at(r: u32, c: u32, n: u32) -> u32 {
    if (MAPS) {
        return c * n + r;
    }
    return r * p.cols + c;
}

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {
    let e = flat_group(wid, nwg) * 256u + lid;
    if (e >= p.rows * p.cols) {
        return;
    }
    let r = e / p.cols;
    let c = e % p.cols;
    let out = (p.row0 + r) * p.cols + c;
    if (r >= p.first3) {
        y[out] = x3[at(r - p.first3, c, p.rows - p.first3)];
    } else if (r >= p.first2) {
        y[out] = x2[at(r - p.first2, c, p.first3 - p.first2)];
    } else if (r >= p.first1) {
        y[out] = x1[at(r - p.first1, c, p.first2 - p.first1)];
    } else {
        y[out] = x0[at(r, c, p.first1)];
    }
}
