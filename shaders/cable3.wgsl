// Three-cable suspended point mass (paper §V-B), src/system/cable3.rs, the same operations
// in the same order. Parameters: [g, k, L0, b, ax, ay, bx, by, cx, cy] (pivots A, B, C in
// the plane z = 0). Inputs: the winches, cable i's rest length L0 + u_i (L0 + 0 = L0: the
// unforced system).

const DIM: u32 = 6u;
const N_SWITCH: u32 = 3u;
const N_INPUT: u32 = 3u;
alias State = array<Real, DIM>;

// (P - P_i, |P - P_i|)
fn cable_offset(x: State, i: u32) -> vec4<Real> {
    let d = vec3<Real>(x[0] - param(4u + 2u * i), x[1] - param(5u + 2u * i), x[2]);
    return vec4<Real>(d, sqrt(d.x * d.x + d.y * d.y + d.z * d.z));
}

// Cable i's rest length with its winch.
fn rest_length(i: u32) -> Real {
    return param(2u) + input(i);
}

// Cable stretch dL_i = |P - P_i| - (L0 + u_i).
fn switch_value(x: State, i: u32) -> Real {
    return cable_offset(x, i).w - rest_length(i);
}

// H = |v|^2 / 2 + g z + sum_i (k / 2) max(dL_i, 0)^2 (the autonomous energy: the sampling
// kernels never set an input)
fn energy(x: State) -> Real {
    let kinetic = 0.5 * (x[3] * x[3] + x[4] * x[4] + x[5] * x[5]);
    var elastic: Real = 0.0;
    for (var i = 0u; i < 3u; i++) {
        let s = max(switch_value(x, i), 0.0);
        elastic += 0.5 * param(1u) * s * s;
    }
    return kinetic + param(0u) * x[2] + elastic;
}

fn rhs(x: State, mode: u32) -> State {
    let b = param(3u);
    var acc = vec3<Real>(-b * x[3], -b * x[4], -param(0u) - b * x[5]);
    for (var i = 0u; i < 3u; i++) {
        if ((mode & (1u << i)) != 0u) {
            let o = cable_offset(x, i);
            // Tension k dL along the unit vector towards the pivot.
            acc += (-param(1u) * (o.w - rest_length(i)) / o.w) * o.xyz;
        }
    }
    return State(x[3], x[4], x[5], acc.x, acc.y, acc.z);
}
