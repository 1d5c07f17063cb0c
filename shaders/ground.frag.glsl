#version 330 core
// Ground colour with the soft contact shadow (a Poisson-disc blur of the shadow pass) and a fade
// into the background, so it reads as a floor, not a tile.
uniform sampler2D u_shadow;
uniform vec3 u_color;
uniform vec3 u_background;
uniform float u_texel;   // one shadow texel in uv
uniform float u_strength;  // 0: no shadow
in vec2 v_uv;
in vec2 v_local;
in vec3 v_world;
out vec4 f_color;
const vec2 DISC[12] = vec2[](vec2(-0.326, -0.406), vec2(-0.840, -0.074), vec2(-0.696, 0.457),
    vec2(-0.203, 0.621), vec2(0.962, -0.195), vec2(0.473, -0.480), vec2(0.519, 0.767),
    vec2(0.185, -0.893), vec2(0.507, 0.064), vec2(0.896, 0.412), vec2(-0.322, -0.933), vec2(-0.792, -0.598));
void main() {
    float occ = texture(u_shadow, v_uv).r * 0.25;
    for (int i = 0; i < 12; i++) {
        occ += texture(u_shadow, v_uv + DISC[i] * u_texel * 6.0).r * 0.0375;
        occ += texture(u_shadow, v_uv + DISC[i] * u_texel * 20.0).r * 0.025;
    }
    vec3 c = u_color * (1.0 - u_strength * 0.75 * clamp(1.6 * occ, 0.0, 1.0));
    float fade = smoothstep(0.55, 1.0, length(v_local));
    vec3 lin = mix(c, pow(u_background, vec3(2.2)), fade);
    f_color = vec4(pow(lin, vec3(1.0 / 2.2)), 1.0);
}
