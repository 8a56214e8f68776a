// Explicit Runge–Kutta substeps with switch location: src/integrate.rs, step for step, in
// `Real` (f64 or f32). The step (from the method's tableau, generated) and the event
// constants (MAX_EVENTS_PER_SUBSTEP, MAX_ROOT_ITERATIONS, ROOT_TIME_TOL) are generated from
// the Rust constants.

// One explicit RK step of size h in the frozen mode, `rk_step(x, mode, h) -> State`, is
// generated from the tableau of the integrator's method, RK4 or RK8
// (gpu::shader::rk_step_source): a `let` per stage and the coefficients as literals, zero
// ones left out.

struct Located {
    tau: Real,
    state: State,
}

// Illinois regula falsi on tau -> s_i(rk_step(x, mode, tau)), bracketed by [0, t_hi];
// returns the first time found on the new side and the state there (`locate_switch`).
fn locate_switch(x: State, mode: u32, i: u32, fa0: Real, fb0: Real, t_hi: Real, hi_state: State) -> Located {
    let old_side = (mode & (1u << i)) != 0u;
    var a: Real = 0.0;
    var fa = fa0;
    var b = t_hi;
    var fb = fb0;
    var state = hi_state;
    var retained = 0;
    let tol = ROOT_TIME_TOL * t_hi;
    for (var it = 0u; it < MAX_ROOT_ITERATIONS; it++) {
        if (b - a <= tol) {
            break;
        }
        var c = b - fb * (b - a) / (fb - fa);
        if (!(c > a && c < b)) {
            c = 0.5 * (a + b);
        }
        let trial = rk_step(x, mode, c);
        let fc = switch_value(trial, i);
        if ((fc >= 0.0) == old_side) {
            a = c;
            fa = fc;
            if (retained == -1) {
                fb *= 0.5;
            }
            retained = -1;
        } else {
            b = c;
            fb = fc;
            state = trial;
            if (retained == 1) {
                fa *= 0.5;
            }
            retained = 1;
        }
    }
    return Located(b, state);
}

// One substep of size h: frozen-mode steps, restarted at each located switch (`substep`).
fn substep(x0: State, h: Real, locate: bool) -> State {
    var x = x0;
    var left = h;
    var located = 0u;
    if (N_SWITCH > 0u && locate) {
        located = MAX_EVENTS_PER_SUBSTEP;
    }
    for (var ev = 0u; ev < located; ev++) {
        let mode = mode_of(x);
        let trial = rk_step(x, mode, left);
        let end_mode = mode_of(trial);
        if (end_mode == mode) {
            return trial;
        }
        // Earliest switch among those that changed; `event` holds the state there.
        var best_tau = left;
        var found = false;
        var event = trial;
        for (var i = 0u; i < N_SWITCH; i++) {
            let bit = 1u << i;
            if (((end_mode ^ mode) & bit) == 0u) {
                continue;
            }
            // Has switch i changed by the current best time?
            var end_state = trial;
            if (found) {
                end_state = event;
            }
            let end_value = switch_value(end_state, i);
            if ((end_value >= 0.0) == ((mode & bit) != 0u)) {
                continue;
            }
            let loc = locate_switch(x, mode, i, switch_value(x, i), end_value, best_tau, end_state);
            best_tau = loc.tau;
            event = loc.state;
            found = true;
        }
        if (!found) {
            return rk_step(x, mode, left);
        }
        x = event;
        left -= best_tau;
        if (left <= ROOT_TIME_TOL * h) {
            return x;
        }
    }
    return rk_step(x, mode_of(x), left);
}
