#version 330 core
// A screen-space overlay (HUD text, help): a textured rectangle in pixels from the top left.
uniform vec2 u_viewport;  // pixels
uniform vec4 u_rect;      // x, y, width, height in pixels
in vec2 in_corner;        // 0..1
out vec2 v_uv;
void main() {
    vec2 px = u_rect.xy + in_corner * u_rect.zw;
    v_uv = vec2(in_corner.x, in_corner.y);
    gl_Position = vec4(px.x / u_viewport.x * 2.0 - 1.0, 1.0 - px.y / u_viewport.y * 2.0, 0.0, 1.0);
}
