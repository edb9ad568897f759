// State I/O of the 12-component models (A and B): columns 0-2, 3-5, 6-8, 9-11 of the SoA
// state buffer to the four blocks of `State` (b2.w unused, kept 0). Model Q has its own.

fn load_state(i: u32) -> State {
    return State(load3(0u, i), load3(3u, i), vec4<f32>(load3(6u, i), 0.0), load3(9u, i));
}

fn store_state(i: u32, x: State) {
    store3(0u, i, x.b0);
    store3(3u, i, x.b1);
    store3(6u, i, x.b2.xyz);
    store3(9u, i, x.b3);
}
