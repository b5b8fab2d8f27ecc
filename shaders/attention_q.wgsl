// attn_split's queries as stored in q (attention_q_proj.wgsl's counterpart).

fn begin_query(i: u32, h: u32, lid: u32) {}

// Columns 4c..4c + 4 of query i's head h.
fn query4(i: u32, h: u32, c: u32) -> vec4<f32> {
    return load4_q(i * p.heads * HEAD_DIM + h * HEAD_DIM + 4u * c);
}
